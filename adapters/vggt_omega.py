"""The ``vggt-omega`` adapter: VGGT-Omega (facebookresearch/vggt-omega).

A model is VGGT-Omega when some submodule (the aggregator) holds a ModuleList ``inter_frame_blocks``
and a matching list ``inter_frame_attention_types``. Targets are ``<aggregator>.inter_frame_blocks.{i}.attn``
where the type is "global" (19 of 24 upstream); the "register" blocks attend over the special
tokens of all frames only and are left alone, as are the frame blocks, encoder and camera trunk.

``SelfAttention.forward(x, attn_bias=None, rope=None)`` differs from the common recipe: ``qkv`` is a
``LinearKMaskedBias`` (its K bias is masked, so it must be called as a module), ``q_norm``/``k_norm``
may be None, there is no ``head_dim``, and the RoPE tables ``(sin, cos)`` arrive as the ``rope``
argument (None for global blocks). An unloaded model has NaN ``bias_mask`` buffers: `check_model`
refuses it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import torch
from torch import Tensor, nn

from primeify.data.preprocess import center_crop, resize
from primeify.errors import UninitializedWeightsError
from primeify.geometry import points_from_depth, pose_encoding_to_extri_intri
from primeify.layers.spec import AttentionSpec, BoundCall

from .base import Adapter, import_upstream, load_weights, read_state_dict, upstream_or_twin
from .common import drop_disabled_heads, find_submodules, flatten_outputs, join_path

__all__ = ["VGGTOmegaAdapter", "OmegaAttentionSpec"]

_EXPECTED = ("VGGT-Omega aggregator (a submodule with a ModuleList `inter_frame_blocks` of blocks with "
             "`.attn.qkv` and a matching list `inter_frame_attention_types`)")


@dataclass(frozen=True)
class OmegaAttentionSpec(AttentionSpec):
    """VGGT-Omega's ``SelfAttention``: the RoPE tables are the ``rope`` argument, applied by the module itself."""

    arg_names: tuple[str, ...] = ("attn_bias", "rope")
    pos_arg: str | None = "rope"
    mask_arg: str | None = "attn_bias"

    def rope(self, base: nn.Module, call: BoundCall) -> Callable[[Tensor, Any], Tensor] | None:
        return None  # no RoPE attribute: `qkv` applies the `rope` argument with the module's own `apply_rope`

    def dropout_p(self, base: nn.Module) -> float:
        return 0.0  # upstream builds `attn_drop` but never applies it

    def qkv(self, base: nn.Module, x: Tensor, call: BoundCall) -> tuple[Tensor, Tensor, Tensor]:
        q, k, v = super().qkv(base, x, call)  # module-called qkv (masked K bias), q/k norms when not None
        if call.get("rope") is not None:
            # Rotates only the trailing patch tokens, in the tables' dtype, exactly as upstream does.
            q, k = cast(Callable[..., tuple[Tensor, Tensor]], base.apply_rope)(q, k, call["rope"])
        return q, k, v


_SPEC = OmegaAttentionSpec()


def _is_aggregator(module: nn.Module) -> bool:
    """Whether ``module`` is laid out like VGGT-Omega's ``Aggregator``."""
    blocks, types = getattr(module, "inter_frame_blocks", None), getattr(module, "inter_frame_attention_types", None)
    return (isinstance(blocks, nn.ModuleList) and isinstance(types, (list, tuple)) and len(blocks) == len(types) > 0
            and all(hasattr(getattr(block, "attn", None), "qkv") for block in blocks))


def _aspect_crop(height: int, width: int) -> tuple[int, int]:
    """Upstream's centre crop of extreme images to an aspect ratio h / w in [0.5, 2]."""
    aspect = height / max(width, 1)
    if aspect < 0.5:
        return height, min(width, max(1, round(height / 0.5)))
    if aspect > 2.0:
        return min(height, max(1, round(width * 2.0))), width
    return height, width


class VGGTOmegaAdapter(Adapter):
    """VGGT-Omega: 19 global inter-frame attention layers over (B, S*P, C), no RoPE, 17 special tokens.

    ``resolution`` is the token budget of upstream's "balanced" preprocessing: (512 / 16)^2 patches.
    """

    name = "vggt-omega"
    description = "VGGT-Omega (facebookresearch/vggt-omega): aggregator.inter_frame_blocks.{i}.attn, global ones"
    expected = _EXPECTED
    install = "pip install git+https://github.com/facebookresearch/vggt-omega"
    patch_size = 16
    special_tokens = 17  # camera + 16 registers
    default_resolution = (448, 592)  # a 4:3 image, balanced 512: 28 x 37 patches + 17 = 1053 tokens
    sizes = ("full",)  # VGGT-Omega 1B
    resolution = 512

    # -- the module tree -------------------------------------------------------------------------
    def detect(self, model: nn.Module) -> bool:
        return bool(find_submodules(model, _is_aggregator))

    def targets(self, model: nn.Module) -> list[str]:
        return [join_path(path, f"inter_frame_blocks.{i}.attn")
                for path, aggregator in find_submodules(model, _is_aggregator)
                for i, kind in enumerate(cast(Sequence[str], aggregator.inter_frame_attention_types)) if kind == "global"]

    def spec(self, model: nn.Module, path: str, module: nn.Module) -> AttentionSpec:
        return _SPEC

    def check_model(self, model: nn.Module) -> None:
        """Refuse a model that is not VGGT-Omega, or whose checkpoint was never loaded (NaN ``bias_mask``)."""
        super().check_model(model)
        targets = self.targets(model)
        unloaded = [path for path in targets if _nan_bias_mask(model.get_submodule(path))]
        if unloaded:
            raise UninitializedWeightsError(
                f"{len(unloaded)} of {len(targets)} global-attention layers have a NaN `qkv.bias_mask` (first: "
                f"{unloaded[0]}.qkv.bias_mask): the checkpoint was not loaded, so the weights are uninitialised and "
                "every output would be NaN. Load the checkpoint first (model.load_state_dict(torch.load(path, "
                "map_location='cpu', weights_only=True)), or primeify's adapter build(path)); for a random-weight "
                "run call primeify.twins.vggt_omega.reset_uninitialized(model)"
            )

    # -- running it ------------------------------------------------------------------------------
    def forward(self, model: nn.Module, images: Tensor) -> dict[str, Tensor]:
        return flatten_outputs(model(images))

    def geometry(self, outputs: dict[str, Tensor], height: int, width: int) -> dict[str, Tensor]:
        """VGGT-Omega predicts no point map: points are unprojected from depth and cameras."""
        extrinsics, intrinsics = pose_encoding_to_extri_intri(outputs["pose_enc"], (height, width))
        depth = outputs["depth"][..., 0]
        return {"depth": depth, "extrinsics": extrinsics, "points": points_from_depth(depth, intrinsics, extrinsics)}

    # -- images ----------------------------------------------------------------------------------
    def target_size(self, height: int, width: int) -> tuple[int, int]:
        """Balanced mode: about (512/16)^2 patches at the (clamped) aspect ratio (1296x864 -> 416x624)."""
        height, width = _aspect_crop(height, width)
        aspect = height / max(width, 1)
        patches = (self.resolution // self.patch_size) ** 2
        w_patches = math.sqrt(patches / aspect)
        h_patches = patches / w_patches  # from the unrounded width, as upstream
        return max(1, round(h_patches)) * self.patch_size, max(1, round(w_patches)) * self.patch_size

    def preprocess(self, images: Tensor) -> Tensor:
        """Images (S, 3, h, w) in [0, 1] -> (S, 3, H, W): centre crop to aspect [0.5, 2], then bicubic resize."""
        size = self.target_size(*images.shape[-2:])
        return resize(center_crop(images, _aspect_crop(*images.shape[-2:])), size)

    # -- building --------------------------------------------------------------------------------
    def tiny_model(self, seed: int = 0) -> nn.Module:
        from primeify.twins.vggt_omega import tiny

        return tiny(seed=seed, reset=True)

    def full_model(self, size: str = "full") -> tuple[nn.Module, str]:
        from primeify.twins.vggt_omega import VGGTOmega, reset_uninitialized

        self.check_size(size)
        model, note = upstream_or_twin("vggt_omega.models", "VGGTOmega", VGGTOmega, "VGGT-Omega 1B")
        return reset_uninitialized(model), note  # upstream leaves bias masks and LayerScales to its checkpoint

    def build(self, weights: str | Path, **kwargs: Any) -> nn.Module:
        """Upstream ``vggt_omega.models.VGGTOmega(**kwargs)`` loaded strictly from a local checkpoint, in eval mode.

        Args:
            weights: a ``.pt`` or ``.safetensors`` state dict, or a folder holding the HF facebook/VGGT-Omega
                file (``vggt_omega_1b_512.pt``; ``vggt_omega_1b_256_text.pt`` with ``enable_alignment=True``).
            kwargs: arguments of upstream ``VGGTOmega``; the checkpoint's keys of disabled heads are skipped.

        Raises:
            ImportError: the upstream package is not installed (names the install command).
            BackboneMismatchError: the checkpoint is of another backbone or size.
        """
        upstream = import_upstream("vggt_omega.models", self.install, self.name)
        release = "vggt_omega_1b_256_text.pt" if kwargs.get("enable_alignment") else "vggt_omega_1b_512.pt"
        state = read_state_dict(weights, (release, "model.safetensors", "model.pt"))
        model = upstream.VGGTOmega(**kwargs)
        return load_weights(model, drop_disabled_heads(model, state), str(weights), self.name).eval()


def _nan_bias_mask(attn: nn.Module) -> bool:
    mask = getattr(attn.qkv, "bias_mask", None)
    return isinstance(mask, Tensor) and not mask.is_meta and bool(torch.isnan(mask).any())
