"""Structural twin of VGGT-Omega (facebookresearch/vggt-omega @ 39a0cb8a) for tests, demos, benchmarks.

Pure torch. Same class names (``VGGTOmega``, ``Aggregator``, ``SelfAttentionBlock``, ``SelfAttention``,
``LinearKMaskedBias``, ``LayerScale``, ``RopePositionEmbedding``, ``DinoVisionTransformer``,
``CameraHead``, ``DenseHead``) and module paths (``aggregator.{patch_embed, rope_embed, frame_blocks,
inter_frame_blocks.{i}.attn}``, ``camera_head.trunk.{i}.attn``; one attention class everywhere).
``aggregator.inter_frame_attention_types[i]`` is "global" (sees (B, S*P, C), no RoPE) or "register"
(blocks 2, 6, 9, 14, 20: camera + register tokens of all frames only, (B, S*17, C)). The aggregator calls
``block(tokens, rope)`` / ``block(tokens, None)``; blocks call ``attn(norm1(x), rope=rope)``;
``SelfAttention.forward(x, attn_bias=None, rope=None)``; q/k norms are ``None`` when off; no
``head_dim``. ``qkv`` is ``LinearKMaskedBias`` (effective bias ``bias * bias_mask``); ``bias_mask`` is
NaN after construction outside the encoder, so a random model outputs NaN until
``reset_uninitialized``. Tokens per frame ``[camera, 16 registers, patches]`` (``patch_token_start``
17); the aggregator list holds (B,S,P,2C) at ``cached_layer_indices`` and ``None`` elsewhere. Outputs
``camera_and_register_tokens`` (B,S,17,2C), ``pose_enc`` (B,S,9), ``depth`` (B,S,H,W,1), ``depth_conf``
(B,S,H,W), ``images`` (eval); images (B,S,3,H,W) in [0, 1], H, W multiples of 16; bf16 autocast on CUDA.

Aggregator and camera head (with ``encoder_depth=24, encoder_heads=16``) have upstream's state-dict
keys and numerics. Simplified: ``DenseHead`` is a per-patch linear decoder, no text-alignment head,
``LayerScale.gamma`` starts as NaN (upstream ``torch.empty``: arbitrary memory).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Optional, TypeVar, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

_RESNET_MEAN = (0.485, 0.456, 0.406)
_RESNET_STD = (0.229, 0.224, 0.225)
Rope = Optional[tuple[Tensor, Tensor]]
_ModuleT = TypeVar("_ModuleT", bound=nn.Module)


class LinearKMaskedBias(nn.Linear):
    """Linear (dim -> 3*dim) whose bias is multiplied by ``bias_mask`` (1 for q and v rows, 0 for k)."""

    bias_mask: Tensor

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        if self.out_features % 3:
            raise ValueError("LinearKMaskedBias needs out_features divisible by 3")
        if self.bias is not None:
            self.register_buffer("bias_mask", torch.full_like(self.bias, math.nan))

    def forward(self, input: Tensor) -> Tensor:
        bias = None if self.bias is None else self.bias * self.bias_mask.to(self.bias.dtype)
        return F.linear(input, self.weight, bias)


class LayerScale(nn.Module):
    def __init__(self, dim: int, init_values: float = 1e-5) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), math.nan))
        self.init_values = init_values

    def reset_parameters(self) -> None:
        nn.init.constant_(self.gamma, self.init_values)

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Mlp(nn.Module):
    def __init__(self, in_features: int, hidden_features: int, bias: bool = True) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features, bias=bias)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_features, in_features, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


def _rotate_half(x: Tensor) -> Tensor:
    a, b = x.chunk(2, dim=-1)
    return torch.cat([-b, a], dim=-1)


class SelfAttention(nn.Module):
    """qkv -> optional per-head q/k LayerNorm -> optional RoPE on the trailing patch tokens -> SDPA -> proj."""

    def __init__(self, dim: int, num_heads: int = 8, qkv_bias: bool = False, proj_bias: bool = True,
                 attn_drop: float = 0.0, proj_drop: float = 0.0, mask_k_bias: bool = False,
                 use_qk_norm: bool = False) -> None:
        super().__init__()
        self.num_heads = num_heads
        head_dim = dim // num_heads
        self.scale = head_dim ** -0.5
        self.use_qk_norm = use_qk_norm
        self.q_norm = nn.LayerNorm(head_dim, eps=1e-5) if use_qk_norm else None
        self.k_norm = nn.LayerNorm(head_dim, eps=1e-5) if use_qk_norm else None
        self.qkv = (LinearKMaskedBias if mask_k_bias else nn.Linear)(dim, dim * 3, bias=qkv_bias)
        self.attn_drop = nn.Dropout(attn_drop)
        self.proj = nn.Linear(dim, dim, bias=proj_bias)
        self.proj_drop = nn.Dropout(proj_drop)

    def apply_rope(self, q: Tensor, k: Tensor, rope: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
        """Rotate the last ``sin.shape[-2]`` tokens in the rope dtype; leading (special) tokens pass."""
        sin, cos = rope
        out = []
        for t in (q, k):
            prefix = t.shape[-2] - sin.shape[-2]
            if prefix < 0:
                raise ValueError("more RoPE positions than tokens")
            r = t.to(sin.dtype)
            body = r[:, :, prefix:] * cos + _rotate_half(r[:, :, prefix:]) * sin
            out.append(torch.cat([r[:, :, :prefix], body], dim=-2).to(t.dtype))
        return out[0], out[1]

    def compute_attention(self, qkv: Tensor, attn_bias: Tensor | None = None, rope: Rope = None) -> Tensor:
        if attn_bias is not None:
            raise ValueError("attn_bias is not supported")
        B, N, _ = qkv.shape
        C = self.qkv.in_features
        q, k, v = qkv.reshape(B, N, 3, self.num_heads, C // self.num_heads).unbind(2)
        q, k, v = q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)
        if self.q_norm is not None and self.k_norm is not None:  # use_qk_norm
            q, k = self.q_norm(q), self.k_norm(k)
        if rope is not None:
            q, k = self.apply_rope(q, k, rope)
        return F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, N, C)

    def forward(self, x: Tensor, attn_bias: Tensor | None = None, rope: Rope = None) -> Tensor:
        return self.proj_drop(self.proj(self.compute_attention(self.qkv(x), attn_bias=attn_bias, rope=rope)))


class SelfAttentionBlock(nn.Module):
    """``x + ls1(attn(norm1(x), rope=rope))`` then ``+ ls2(mlp(norm2(.)))``; accepts a tensor or a list."""

    def __init__(self, dim: int, num_heads: int, ffn_ratio: float = 4.0, qkv_bias: bool = False,
                 proj_bias: bool = True, ffn_bias: bool = True, init_values: float | None = None,
                 norm_eps: float = 1e-5, mask_k_bias: bool = False, use_qk_norm: bool = False) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = SelfAttention(dim, num_heads=num_heads, qkv_bias=qkv_bias, proj_bias=proj_bias,
                                  mask_k_bias=mask_k_bias, use_qk_norm=use_qk_norm)
        self.ls1 = LayerScale(dim, init_values) if init_values else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * ffn_ratio), bias=ffn_bias)
        self.ls2 = LayerScale(dim, init_values) if init_values else nn.Identity()

    def _one(self, x: Tensor, rope: Rope) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), rope=rope))
        return x + self.ls2(self.mlp(self.norm2(x)))

    def forward(self, x_or_x_list: Tensor | list[Tensor], rope_or_rope_list=None):
        if isinstance(x_or_x_list, Tensor):
            return self._one(x_or_x_list, rope_or_rope_list)
        ropes = rope_or_rope_list or [None] * len(x_or_x_list)
        return [self._one(x, r) for x, r in zip(x_or_x_list, ropes)]


class RopePositionEmbedding(nn.Module):
    """Axial RoPE tables: coords (i+0.5)/norm -> [-1, 1], angles 2*pi*c/period, layout [h | w] tiled twice."""

    periods: Tensor

    def __init__(self, embed_dim: int, *, num_heads: int, base: float = 100.0, normalize_coords: str = "separate",
                 dtype: torch.dtype | None = None) -> None:
        super().__init__()
        if embed_dim % (4 * num_heads):
            raise ValueError("embed_dim must be divisible by 4 * num_heads")
        self.D_head, self.base, self.normalize_coords = embed_dim // num_heads, base, normalize_coords
        self.dtype = dtype
        self.register_buffer("periods", torch.empty(self.D_head // 4, dtype=dtype), persistent=True)
        self._init_weights()

    def _init_weights(self) -> None:
        n = self.D_head // 4
        self.periods.data = self.base ** (2 * torch.arange(n, dtype=self.dtype) / (self.D_head // 2))

    def forward(self, *, H: int, W: int) -> tuple[Tensor, Tensor]:
        dd: dict[str, Any] = {"device": self.periods.device, "dtype": self.dtype}
        norm = {"max": (max(H, W),) * 2, "min": (min(H, W),) * 2, "separate": (H, W)}[self.normalize_coords]
        ch, cw = torch.arange(0.5, H, **dd) / norm[0], torch.arange(0.5, W, **dd) / norm[1]
        coords = torch.stack(torch.meshgrid(ch, cw, indexing="ij"), dim=-1).flatten(0, 1) * 2.0 - 1.0
        angles = (2 * math.pi * coords[:, :, None] / self.periods[None, None, :]).flatten(1, 2).tile(2)
        return torch.sin(angles), torch.cos(angles)


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int = 16, in_chans: int = 3, embed_dim: int = 1024) -> None:
        super().__init__()
        self.patch_size = (patch_size, patch_size)
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)
        self.norm = nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        return self.norm(self.proj(x).permute(0, 2, 3, 1))  # (N, h, w, C)


class DinoVisionTransformer(nn.Module):
    """DINOv3-style encoder (cls + 4 storage tokens, RoPE, masked-K qkv); returns ``x_norm_patchtokens``."""

    def __init__(self, patch_size: int = 16, embed_dim: int = 1024, depth: int = 24, num_heads: int = 16,
                 n_storage_tokens: int = 4) -> None:
        super().__init__()
        self.patch_size, self.n_storage_tokens = patch_size, n_storage_tokens
        self.patch_embed = PatchEmbed(patch_size, 3, embed_dim)
        self.cls_token = nn.Parameter(torch.empty(1, 1, embed_dim))
        self.storage_tokens = nn.Parameter(torch.empty(1, n_storage_tokens, embed_dim))
        self.rope_embed = RopePositionEmbedding(embed_dim, num_heads=num_heads, base=100, normalize_coords="max",
                                                dtype=torch.float32)
        self.blocks = nn.ModuleList(SelfAttentionBlock(embed_dim, num_heads, 4.0, True, init_values=1e-5,
                                                       mask_k_bias=True) for _ in range(depth))
        self.norm = nn.LayerNorm(embed_dim, eps=1e-5)
        self.mask_token = nn.Parameter(torch.empty(1, embed_dim))
        self.init_weights()

    def init_weights(self) -> None:
        self.rope_embed._init_weights()
        nn.init.normal_(self.cls_token, std=0.02)
        nn.init.normal_(self.storage_tokens, std=0.02)
        nn.init.zeros_(self.mask_token)
        for mod in self.modules():
            if isinstance(mod, nn.Linear):
                nn.init.trunc_normal_(mod.weight, std=0.02)
                if mod.bias is not None:
                    nn.init.zeros_(mod.bias)
        reset_uninitialized(self)

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        x = self.patch_embed(x)
        n, h, w, _ = x.shape
        cls = (self.cls_token + 0 * self.mask_token).expand(n, -1, -1)
        x = torch.cat([cls, self.storage_tokens.expand(n, -1, -1), x.flatten(1, 2)], dim=1)
        for blk in self.blocks:
            x = blk(x, self.rope_embed(H=h, W=w))
        return {"x_norm_patchtokens": self.norm(x)[:, 1 + self.n_storage_tokens:]}


def slice_expand_and_flatten(token: Tensor, B: int, S: int) -> Tensor:
    """(1, 2, X, C) -> (B*S, X, C): slot 0 for the first frame, slot 1 for every other frame."""
    first = token[:, :1].expand(B, 1, *token.shape[2:])
    rest = token[:, 1:].expand(B, S - 1, *token.shape[2:])
    return torch.cat([first, rest], dim=1).reshape(B * S, *token.shape[2:])


class Aggregator(nn.Module):
    """Frame blocks (with RoPE) alternating with inter-frame blocks (global or register-only, no RoPE)."""

    _resnet_mean: Tensor
    _resnet_std: Tensor

    def __init__(self, patch_size: int = 16, embed_dim: int = 1024, depth: int = 24, num_heads: int = 16,
                 mlp_ratio: float = 4.0, num_register_tokens: int = 16,
                 register_attention_block_indices: Sequence[int] = (2, 6, 9, 14, 20),
                 cached_layer_indices: Sequence[int] = (4, 11, 17, 23), *, encoder_depth: int = 24,
                 encoder_heads: int = 16) -> None:
        super().__init__()
        self.patch_embed = DinoVisionTransformer(patch_size, embed_dim, encoder_depth, encoder_heads)
        self.rope_embed = RopePositionEmbedding(embed_dim, num_heads=num_heads, base=100, normalize_coords="max",
                                                dtype=torch.float32)

        def make() -> nn.ModuleList:
            return nn.ModuleList(SelfAttentionBlock(embed_dim, num_heads, mlp_ratio, True, init_values=1e-5,
                                                    mask_k_bias=True, use_qk_norm=True) for _ in range(depth))

        self.frame_blocks, self.inter_frame_blocks = make(), make()
        self.depth, self.patch_size = depth, patch_size
        self.cached_layer_indices = set(cached_layer_indices)
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, embed_dim) * 1e-3)
        self.register_token = nn.Parameter(torch.randn(1, 2, num_register_tokens, embed_dim) * 1e-3)
        self.patch_token_start = 1 + num_register_tokens
        self.inter_frame_attention_types = ["global"] * depth
        for i in register_attention_block_indices:
            if not 0 <= i < depth:
                raise ValueError(f"register_attention_block_indices contains invalid block index {i}")
            self.inter_frame_attention_types[i] = "register"
        self.register_buffer("_resnet_mean", torch.tensor(_RESNET_MEAN).view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("_resnet_std", torch.tensor(_RESNET_STD).view(1, 1, 3, 1, 1), persistent=False)

    def forward(self, images: Tensor) -> tuple[list[Tensor | None], int]:
        B, S, C_in, H, W = images.shape
        if C_in != 3:
            raise ValueError(f"Expected 3 input channels, got {C_in}")
        x = ((images - self._resnet_mean) / self._resnet_std).reshape(B * S, C_in, H, W)
        patches = self.patch_embed(x)["x_norm_patchtokens"]
        tokens = torch.cat([slice_expand_and_flatten(self.camera_token, B, S),
                            slice_expand_and_flatten(self.register_token, B, S), patches], dim=1)
        _, P, C = tokens.shape
        with torch.no_grad():
            sin, cos = self.rope_embed(H=H // self.patch_size, W=W // self.patch_size)
        rope = (sin.float(), cos.float())
        k = self.patch_token_start
        outputs: list[Tensor | None] = []
        for i in range(self.depth):
            tokens = self.frame_blocks[i](tokens.reshape(B * S, P, C), rope)
            frame_tokens = tokens.reshape(B, S, P, C)
            if self.inter_frame_attention_types[i] == "global":
                tokens = self.inter_frame_blocks[i](tokens.reshape(B, S * P, C), None).reshape(B, S, P, C)
            else:
                special = self.inter_frame_blocks[i](frame_tokens[:, :, :k].reshape(B, S * k, C), None)
                tokens = torch.cat([special.reshape(B, S, k, C), frame_tokens[:, :, k:]], dim=2)
            outputs.append(torch.cat([frame_tokens, tokens], dim=-1) if i in self.cached_layer_indices else None)
        return outputs, self.patch_token_start


class CameraHead(nn.Module):
    """Four ``SelfAttentionBlock``s (no q/k norm) over camera + register tokens of all frames -> (B,S,9)."""

    def __init__(self, dim_in: int = 2048, num_heads: int = 16) -> None:
        super().__init__()
        self.token_norm = nn.LayerNorm(dim_in, eps=1e-5)
        self.trunk = nn.ModuleList(SelfAttentionBlock(dim_in, num_heads, 4.0, True, init_values=1e-5,
                                                      mask_k_bias=True) for _ in range(4))
        self.trunk_norm = nn.LayerNorm(dim_in, eps=1e-5)
        self.camera_branch = nn.Sequential(nn.Linear(dim_in, dim_in // 2), nn.GELU(), nn.Linear(dim_in // 2, 9))

    def forward(self, aggregated_tokens_list: list[Tensor | None], patch_token_start: int) -> Tensor:
        tokens = aggregated_tokens_list[-1]
        if tokens is None:
            raise ValueError("Aggregator did not cache the final layer, which CameraHead needs.")
        B, S, _, _ = tokens.shape
        x = self.token_norm(tokens[:, :, :patch_token_start].float()).reshape(B, S * patch_token_start, -1)
        for block in self.trunk:
            x = block(x, None)
        raw = self.camera_branch(self.trunk_norm(x.reshape(B, S, patch_token_start, -1)[:, :, 0]))
        return torch.cat([raw[..., :7], F.relu(raw[..., 7:]) + 0.01], dim=-1)


class DenseHead(nn.Module):
    """Simplified depth head: LayerNorm + Linear per cached layer, summed, per-patch pixel decoder."""

    def __init__(self, dim_in: int = 2048, patch_size: int = 16,
                 intermediate_layer_idx: Sequence[int] = (4, 11, 17, 23), features: int = 64) -> None:
        super().__init__()
        self.patch_size, self.intermediate_layer_idx = patch_size, list(intermediate_layer_idx)
        self.norm = nn.LayerNorm(dim_in, eps=1e-5)
        self.projects = nn.ModuleList(nn.Linear(dim_in, features) for _ in self.intermediate_layer_idx)
        self.decoder = nn.Linear(features, 2 * patch_size * patch_size)

    def forward(self, aggregated_tokens_list: list[Tensor | None], images: Tensor,
                patch_token_start: int) -> tuple[Tensor, Tensor]:
        B, S, _, H, W = images.shape
        feats = []
        for proj, i in zip(self.projects, self.intermediate_layer_idx):
            tokens = aggregated_tokens_list[i]
            if tokens is None:
                raise ValueError(f"Aggregator did not cache layer {i}, which DenseHead needs.")
            feats.append(proj(self.norm(tokens[:, :, patch_token_start:].float())))
        h, w, p = H // self.patch_size, W // self.patch_size, self.patch_size
        out = self.decoder(sum(feats)).reshape(B * S, h, w, -1).permute(0, 3, 1, 2)
        out = F.pixel_shuffle(out, p).reshape(B, S, 2, h * p, w * p)
        return torch.exp(out[:, :, 0, :, :, None]), 1.0 + torch.exp(out[:, :, 1])


class VGGTOmega(nn.Module):
    """Top model: ``aggregator`` + ``camera_head`` + ``dense_head`` (no text-alignment head)."""

    def __init__(self, patch_size: int = 16, embed_dim: int = 1024, enable_camera: bool = True,
                 enable_depth: bool = True, enable_alignment: bool = False, *, depth: int = 24,
                 num_heads: int = 16, num_register_tokens: int = 16,
                 register_attention_block_indices: Sequence[int] = (2, 6, 9, 14, 20),
                 cached_layer_indices: Sequence[int] = (4, 11, 17, 23), encoder_depth: int = 24,
                 encoder_heads: int = 16, camera_heads: int = 16) -> None:
        super().__init__()
        if enable_alignment:
            raise NotImplementedError("the VGGT-Omega twin has no text-alignment head")
        self.aggregator = Aggregator(patch_size, embed_dim, depth, num_heads, 4.0, num_register_tokens,
                                     register_attention_block_indices, cached_layer_indices,
                                     encoder_depth=encoder_depth, encoder_heads=encoder_heads)
        layers = sorted(cached_layer_indices)
        self.camera_head = CameraHead(2 * embed_dim, camera_heads) if enable_camera else None
        self.dense_head = DenseHead(2 * embed_dim, patch_size, (layers * 4)[-4:]) if enable_depth else None
        self.text_alignment_head = None

    def forward(self, images: Tensor) -> dict[str, Tensor]:
        if images.dim() == 4:
            images = images.unsqueeze(0)
        bf16 = images.is_cuda and torch.cuda.is_bf16_supported()
        with torch.autocast(device_type="cuda", dtype=torch.bfloat16 if bf16 else torch.float16,
                            enabled=images.is_cuda):
            tokens, start = self.aggregator(images)
        if tokens[-1] is None:
            raise ValueError("Aggregator did not cache the final layer, which VGGTOmega needs.")
        out: dict[str, Tensor] = {"camera_and_register_tokens": tokens[-1][:, :, :start].contiguous()}
        with torch.autocast(device_type="cuda", enabled=False):
            if self.camera_head is not None:
                out["pose_enc"] = self.camera_head(tokens, patch_token_start=start)
            if self.dense_head is not None:
                out["depth"], out["depth_conf"] = self.dense_head(tokens, images=images, patch_token_start=start)
        if not self.training:
            out["images"] = images
        return out


def reset_uninitialized(model: _ModuleT) -> _ModuleT:
    """Reset every ``LayerScale`` and set every ``bias_mask`` to 1 with 0 on the K third (in place).

    Classes are matched by name, so this also resets an upstream ``vggt_omega`` model.
    """
    with torch.no_grad():
        for mod in model.modules():
            if type(mod).__name__ == "LayerScale" and hasattr(mod, "reset_parameters"):
                cast(Callable[[], None], mod.reset_parameters)()  # a method, found by name
            mask = getattr(mod, "bias_mask", None)
            if isinstance(mod, nn.Linear) and mask is not None:
                o = mod.out_features
                mask.fill_(1.0)
                mask[o // 3: 2 * o // 3] = 0.0
    return model


def tiny(seed: int | None = 0, reset: bool = True) -> VGGTOmega:
    """Small VGGT-Omega twin (embed_dim 64, 4 heads of 16, depth 4 with block 2 register-only, encoder
    depth 1), eval mode. ``reset=False`` keeps the upstream NaN state of ``bias_mask`` / ``LayerScale``."""
    if seed is not None:
        torch.manual_seed(seed)
    model = VGGTOmega(embed_dim=64, depth=4, num_heads=4, register_attention_block_indices=(2,),
                      cached_layer_indices=(1, 3), encoder_depth=1, encoder_heads=4, camera_heads=4)
    return (reset_uninitialized(model) if reset else model).eval()
