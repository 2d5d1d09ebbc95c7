"""The ``pi3`` adapter: Pi3 and Pi3X (yyfz/Pi3).

A model is Pi3 when some submodule holds a ModuleList ``decoder`` of an even number of blocks whose
``.attn`` has a fused ``qkv`` and a ``rope`` attribute, next to a 4-D ``register_token`` Parameter
(1, 1, 5, C). The class name plays no part, so subclasses, copies and a Pi3 nested in another module
are recognised. Frame and global blocks alternate by parity inside ``decoder`` (even = frame on
(B*N, P, C), odd = global on (B, N*P, C)), so targets are ``<root>.decoder.{i}.attn`` for odd i (18
upstream). The same attention class also lives in the point / conf / camera head trunks (frame
layout) and Pi3X adds pose-injection and metric cross-attention blocks: none of those is a target.

``FlashAttentionRope.forward(x, attn_bias=None, xpos=None)`` accepts ``attn_bias`` and ignores it,
and never applies ``attn_drop``: the spec does the same (no mask argument, no attention dropout).
Upstream runs SDPA inside ``sdpa_kernel([MATH, EFFICIENT_ATTENTION])`` for non-bf16 inputs, which is
the math kernel on the CPU; `PrimeAttention` calls SDPA with the default kernel choice. Outputs agree
to float32 rounding (a few 1e-6; bit-identical under ``sdpa_kernel(MATH)``), and on the CPU a benchmark
against upstream also compares the math kernel with the default one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

from torch import Tensor, nn

from primeify.geometry import c2w_to_w2c
from primeify.layers.spec import AttentionSpec, BoundCall

from .base import Adapter, import_upstream, load_weights, read_state_dict, upstream_or_twin
from .common import find_submodules, flatten_outputs, join_path

__all__ = ["Pi3Adapter", "Pi3AttentionSpec", "PIXEL_LIMIT"]

PIXEL_LIMIT = 255_000  # upstream's image budget

_EXPECTED = ("Pi3 decoder (a submodule with a ModuleList `decoder` of an even number of blocks with "
             "`.attn.qkv` and `.attn.rope`, and a 4-D `register_token` Parameter)")
# Pi3X modules that exist only with use_multimodal=True (upstream `Pi3X.disable_multimodal`).
_PI3X_MULTIMODAL = ("depth_encoder", "depth_emb", "ray_embed", "pose_inject_blk")


@dataclass(frozen=True)
class Pi3AttentionSpec(AttentionSpec):
    """Pi3's ``FlashAttentionRope``: q/k norms cast back to v's dtype before RoPE; ``attn_bias`` ignored."""

    arg_names: tuple[str, ...] = ("attn_bias", "xpos")
    pos_arg: str | None = "xpos"
    mask_arg: str | None = None  # upstream accepts attn_bias and ignores it: so do we

    def dropout_p(self, base: nn.Module) -> float:
        return 0.0  # upstream builds `attn_drop` but never applies it

    def qkv(self, base: nn.Module, x: Tensor, call: BoundCall) -> tuple[Tensor, Tensor, Tensor]:
        B, N, C = x.shape
        H = self.num_heads(base)
        qkv = cast(nn.Module, base.qkv)(x).reshape(B, N, 3, H, C // H).permute(2, 0, 3, 1, 4)  # (3, B, H, N, d)
        q, k, v = qkv.unbind(0)  # (B, H, N, d) each
        # The cast matters under autocast, where LayerNorm returns float32 and RoPE runs in q's dtype.
        q_norm, k_norm = cast(nn.Module, base.q_norm), cast(nn.Module, base.k_norm)
        q, k = q_norm(q).to(v.dtype), k_norm(k).to(v.dtype)
        rope, pos = self.rope(base, call), call.get("xpos")
        if rope is not None and pos is not None:
            q, k = rope(q, pos), rope(k, pos)
        return q, k, v


_SPEC = Pi3AttentionSpec()


def _is_pi3(module: nn.Module) -> bool:
    """Whether ``module`` is laid out like Pi3's top model (decoder + register tokens)."""
    decoder, registers = getattr(module, "decoder", None), getattr(module, "register_token", None)
    if not (isinstance(decoder, nn.ModuleList) and len(decoder) >= 2 and len(decoder) % 2 == 0):
        return False
    if not (isinstance(registers, nn.Parameter) and registers.ndim == 4):
        return False
    return all(hasattr(getattr(block, "attn", None), "qkv") and hasattr(block.attn, "rope") for block in decoder)


class Pi3Adapter(Adapter):
    """Pi3 / Pi3X: 18 global-attention layers over (B, N*P, C), 2D RoPE, 5 register tokens per frame."""

    name = "pi3"
    description = "Pi3 / Pi3X (yyfz/Pi3): decoder.{i}.attn for odd i"
    expected = _EXPECTED
    install = "pip install git+https://github.com/yyfz/Pi3"
    patch_size = 14
    special_tokens = 5  # registers; the decoder has no camera token
    default_resolution = (504, 504)  # 36 x 36 patches + 5 = 1301 tokens
    sizes = ("full",)  # Pi3 (ViT-L encoder, 36-block decoder)

    # -- the module tree -------------------------------------------------------------------------
    def detect(self, model: nn.Module) -> bool:
        return bool(find_submodules(model, _is_pi3))

    def targets(self, model: nn.Module) -> list[str]:
        return [join_path(path, f"decoder.{i}.attn")
                for path, root in find_submodules(model, _is_pi3)
                for i in range(1, len(cast(nn.ModuleList, root.decoder)), 2)]

    def spec(self, model: nn.Module, path: str, module: nn.Module) -> AttentionSpec:
        return _SPEC

    # -- running it ------------------------------------------------------------------------------
    def forward(self, model: nn.Module, images: Tensor) -> dict[str, Tensor]:
        """Every output tensor (Pi3: points, local_points, conf, camera_poses; Pi3X adds rays and metric)."""
        return flatten_outputs(model(images))  # images in [0, 1]: Pi3 normalises them itself

    def geometry(self, outputs: dict[str, Tensor], height: int, width: int) -> dict[str, Tensor]:
        """Pi3's camera_poses are camera-to-world; its local points are camera-frame, so z is depth."""
        extrinsics = c2w_to_w2c(outputs["camera_poses"])[..., :3, :]
        return {"depth": outputs["local_points"][..., 2], "extrinsics": extrinsics, "points": outputs["points"]}

    # -- images ----------------------------------------------------------------------------------
    def target_size(self, height: int, width: int) -> tuple[int, int]:
        """Upstream ``load_images_as_tensor``: sides multiples of 14 near the image's aspect ratio, at most
        255,000 pixels (1080x1920 -> 378x672, 480x640 -> 434x574)."""
        p = self.patch_size
        scale = math.sqrt(PIXEL_LIMIT / (width * height)) if width * height > 0 else 1.0
        w_t, h_t = width * scale, height * scale
        k, m = round(w_t / p), round(h_t / p)  # patches across and down
        while (k * p) * (m * p) > PIXEL_LIMIT:
            if k / m > w_t / h_t:
                k -= 1
            else:
                m -= 1
        return max(1, m) * p, max(1, k) * p

    # -- building --------------------------------------------------------------------------------
    def tiny_model(self, seed: int = 0) -> nn.Module:
        from primeify.twins.pi3 import tiny

        return tiny(seed=seed)

    def full_model(self, size: str = "full") -> tuple[nn.Module, str]:
        from primeify.twins.pi3 import Pi3

        self.check_size(size)
        return upstream_or_twin("pi3.models.pi3", "Pi3", Pi3, "Pi3")

    def build(self, weights: str | Path, *, x: bool = False, **kwargs: Any) -> nn.Module:
        """Upstream ``Pi3(**kwargs)`` (or ``Pi3X(**kwargs)``) loaded strictly from a local checkpoint, in eval mode.

        Args:
            weights: a ``.safetensors`` or ``.pt`` state dict, or a folder holding ``model.safetensors``
                (the HF yyfz233/Pi3 and yyfz233/Pi3X layout).
            x: build Pi3X (``pi3.models.pi3x.Pi3X``) instead of Pi3.
            kwargs: constructor arguments of the upstream class. With ``use_multimodal=False`` the
                checkpoint's keys of Pi3X's multimodal branches are skipped.

        Raises:
            ImportError: the upstream package is not installed (names the install command).
            BackboneMismatchError: the checkpoint is of another backbone or of the other variant.
        """
        module, cls = ("pi3.models.pi3x", "Pi3X") if x else ("pi3.models.pi3", "Pi3")
        upstream = import_upstream(module, self.install, self.name)
        state = read_state_dict(weights)
        model = getattr(upstream, cls)(**kwargs)
        absent = {name for name in _PI3X_MULTIMODAL if not hasattr(model, name)} if x else set()
        state = {key: value for key, value in state.items() if key.split(".", 1)[0] not in absent}
        return load_weights(model, state, str(weights), f"{self.name} ({cls})").eval()
