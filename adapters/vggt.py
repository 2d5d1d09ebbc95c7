"""The ``vggt`` adapter: VGGT (facebookresearch/vggt) and models that carry its aggregator.

A model is VGGT when some submodule (the aggregator) holds ModuleLists ``frame_blocks`` and
``global_blocks`` whose blocks have an ``.attn`` with a fused ``qkv``. The class name plays no part,
so subclasses, copies (map-anything's VGGT) and a VGGT nested in another module are recognised.
Targets are ``<aggregator>.global_blocks.{i}.attn`` (24 upstream); the frame blocks, the DINOv2
encoder and the camera-head trunk use the same attention class and are left alone.

Blocks always call ``attn(x, pos=pos)`` with ``pos`` as a keyword, in train mode too (there the
aggregator passes ``pos`` positionally to the checkpointed *block*, which is not replaced).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, cast

from torch import Tensor, nn

from primeify.data.preprocess import center_crop, resize
from primeify.geometry import points_from_depth, pose_encoding_to_extri_intri
from primeify.layers.spec import AttentionSpec

from .base import Adapter, import_upstream, load_weights, read_state_dict, upstream_or_twin
from .common import drop_disabled_heads, find_submodules, flatten_outputs, join_path

__all__ = ["VGGTAdapter"]

_SPEC = AttentionSpec(arg_names=("pos",), pos_arg="pos")  # Attention.forward(x, pos=None); RoPE in `attn.rope`
_EXPECTED = ("VGGT aggregator (a submodule with ModuleLists `frame_blocks` and `global_blocks` of blocks with "
             "`.attn.qkv`)")


def _is_aggregator(module: nn.Module) -> bool:
    """Whether ``module`` is laid out like VGGT's ``Aggregator``."""
    frames, blocks = getattr(module, "frame_blocks", None), getattr(module, "global_blocks", None)
    return (isinstance(frames, nn.ModuleList) and isinstance(blocks, nn.ModuleList) and len(blocks) > 0
            and all(hasattr(getattr(block, "attn", None), "qkv") for block in blocks))


class VGGTAdapter(Adapter):
    """VGGT: 24 global-attention layers over (B, S*P, C), 2D RoPE, 5 special tokens per frame.

    ``width`` is the width of upstream's "crop" preprocessing (``load_and_preprocess_images``).
    """

    name = "vggt"
    description = "VGGT (facebookresearch/vggt): aggregator.global_blocks.{i}.attn"
    expected = _EXPECTED
    install = "pip install git+https://github.com/facebookresearch/vggt"
    patch_size = 14
    special_tokens = 5  # camera + 4 registers
    default_resolution = (392, 518)  # a 4:3 image in crop mode: 28 x 37 patches + 5 = 1041 tokens
    width = 518
    sizes = ("full",)  # VGGT-1B, the one published size

    # -- the module tree -------------------------------------------------------------------------
    def detect(self, model: nn.Module) -> bool:
        return bool(find_submodules(model, _is_aggregator))

    def targets(self, model: nn.Module) -> list[str]:
        return [join_path(path, f"global_blocks.{i}.attn")
                for path, aggregator in find_submodules(model, _is_aggregator)
                for i in range(len(cast(nn.ModuleList, aggregator.global_blocks)))]

    def spec(self, model: nn.Module, path: str, module: nn.Module) -> AttentionSpec:
        return _SPEC

    # -- running it ------------------------------------------------------------------------------
    def forward(self, model: nn.Module, images: Tensor) -> dict[str, Tensor]:
        """Every output tensor; ``pose_enc_list`` becomes ``pose_enc_list.0`` ... ``pose_enc_list.3``."""
        return flatten_outputs(model(images))

    def lean_forward(self, model: nn.Module, images: Tensor) -> dict[str, Tensor]:
        """`forward` with only the 5 of 24 aggregator layers the heads read kept (`primeify.adapters.vggt_lean`)."""
        from .vggt_lean import lean_outputs

        with lean_outputs(model):
            return self.forward(model, images)

    def geometry(self, outputs: dict[str, Tensor], height: int, width: int) -> dict[str, Tensor]:
        extrinsics, intrinsics = pose_encoding_to_extri_intri(outputs["pose_enc"], (height, width))
        depth = outputs["depth"][..., 0]
        points = outputs.get("world_points")
        if points is None:  # camera-and-depth only (the point head dropped, as MapAnything's VGGT): unproject
            points = points_from_depth(depth, intrinsics, extrinsics)
        return {"depth": depth, "extrinsics": extrinsics, "points": points}

    # -- images ----------------------------------------------------------------------------------
    def _resized(self, height: int, width: int) -> tuple[int, int]:
        """Crop mode's resize: width 518, height scaled and rounded (half to even) to the patch grid."""
        return round(height * (self.width / width) / self.patch_size) * self.patch_size, self.width

    def target_size(self, height: int, width: int) -> tuple[int, int]:
        """Crop mode: resize to width 518, then centre-crop the height to at most 518 (640x480 -> 392x518)."""
        new_h, new_w = self._resized(height, width)
        return min(new_h, self.width), new_w

    def preprocess(self, images: Tensor) -> Tensor:
        """Images (S, 3, h, w) in [0, 1] -> (S, 3, H, W): bicubic resize, then the centre crop of tall images."""
        resized = resize(images, self._resized(*images.shape[-2:]))
        return center_crop(resized, self.target_size(*images.shape[-2:]))

    # -- building --------------------------------------------------------------------------------
    def tiny_model(self, seed: int = 0) -> nn.Module:
        from primeify.twins.vggt import tiny

        return tiny(seed=seed)

    def full_model(self, size: str = "full") -> tuple[nn.Module, str]:
        from primeify.twins.vggt import VGGT

        self.check_size(size)
        model, note = upstream_or_twin("vggt.models.vggt", "VGGT", VGGT, "VGGT-1B")
        if "twin" in note:  # its dense heads are one linear layer per patch: the rest of the model is lighter
            note += "; the twin's dense heads are lighter than upstream's DPT heads, so attention's share is larger"
        return model, note

    def build(self, weights: str | Path, **kwargs: Any) -> nn.Module:
        """Upstream ``vggt.models.vggt.VGGT(**kwargs)`` loaded strictly from a local checkpoint, in eval mode.

        Args:
            weights: ``model.pt`` or ``.safetensors`` file, or a folder holding ``model.safetensors``
                or ``model.pt`` (the HF facebook/VGGT-1B layout).
            kwargs: arguments of upstream ``VGGT`` (``enable_track=False`` etc.); the checkpoint's
                keys of disabled heads are skipped.

        Raises:
            ImportError: the upstream package is not installed (names the install command).
            BackboneMismatchError: the checkpoint is of another backbone or size.
        """
        upstream = import_upstream("vggt.models.vggt", self.install, self.name)
        state = read_state_dict(weights, ("model.safetensors", "model.pt"))
        model = upstream.VGGT(**kwargs)
        return load_weights(model, drop_disabled_heads(model, state), str(weights), self.name).eval()
