"""A plain global-attention layer with the common recipe, for `bench layer`, tests and examples.

Fused ``qkv`` (rows [q | k | v]), optional per-head LayerNorm on q and k, optional 2-D RoPE on
q and k, SDPA, ``proj`` and ``proj_drop``: the structure VGGT, Pi3 and DA3 share. This is
primeify's own module, not a copy of any upstream one.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["ReferenceAttention", "Rope2D", "grid_positions"]


class Rope2D(nn.Module):
    """2-D rotary embedding: the first half of each head's channels rotates with the row index,
    the second half with the column index. ``forward(t, pos)`` with t (B, H, N, d), pos (B, N, 2)."""

    def __init__(self, base: float = 100.0) -> None:
        super().__init__()
        self.base = base

    def _rotate(self, t: Tensor, coord: Tensor) -> Tensor:
        d = t.shape[-1]
        inv_freq = self.base ** (-torch.arange(0, d, 2, device=t.device, dtype=torch.float32) / d)  # (d/2,)
        angles = coord.float()[:, None, :, None] * inv_freq  # (B, 1, N, d/2)
        cos, sin = angles.cos().to(t.dtype), angles.sin().to(t.dtype)
        t1, t2 = t[..., : d // 2], t[..., d // 2 :]  # (B, H, N, d/2) each
        cos, sin = torch.cat([cos, cos], dim=-1), torch.cat([sin, sin], dim=-1)  # (B, 1, N, d)
        return t * cos + torch.cat([-t2, t1], dim=-1) * sin

    def forward(self, t: Tensor, pos: Tensor) -> Tensor:
        half = t.shape[-1] // 2
        rows = self._rotate(t[..., :half], pos[..., 0])
        cols = self._rotate(t[..., half:], pos[..., 1])
        return torch.cat([rows, cols], dim=-1)


def grid_positions(batch: int, frames: int, height: int, width: int, special: int = 0) -> Tensor:
    """Positions (B, frames * (special + height * width), 2): (row + 1, col + 1) per patch,
    (0, 0) for each frame's special tokens, as VGGT lays them out."""
    rows, cols = torch.meshgrid(torch.arange(height) + 1, torch.arange(width) + 1, indexing="ij")
    patch = torch.stack([rows.flatten(), cols.flatten()], dim=-1)  # (P, 2)
    frame = torch.cat([torch.zeros(special, 2, dtype=torch.long), patch])  # (special + P, 2)
    return frame.repeat(frames, 1).unsqueeze(0).expand(batch, -1, -1)


class ReferenceAttention(nn.Module):
    """Multi-head self-attention with the common recipe.

    Args:
        dim: model width C.
        num_heads: heads H (head_dim = C / H).
        qk_norm: per-head LayerNorm on q and k.
        rope: apply 2-D RoPE with the ``pos`` argument.
        device: where to create the parameters.
        dtype: dtype of the parameters.
    """

    def __init__(self, dim: int, num_heads: int, qk_norm: bool = True, rope: bool = True, *,
                 device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> None:
        super().__init__()
        factory: dict[str, Any] = {"device": device, "dtype": dtype}
        self.num_heads, self.head_dim = num_heads, dim // num_heads
        self.scale = self.head_dim**-0.5
        self.qkv = nn.Linear(dim, 3 * dim, **factory)
        self.q_norm = nn.LayerNorm(self.head_dim, **factory) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim, **factory) if qk_norm else nn.Identity()
        self.attn_drop = nn.Dropout(0.0)
        self.proj = nn.Linear(dim, dim, **factory)
        self.proj_drop = nn.Dropout(0.0)
        self.rope = Rope2D() if rope else None

    def forward(self, x: Tensor, pos: Tensor | None = None) -> Tensor:
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)  # (3, B, H, N, d)
        q, k, v = qkv.unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None and pos is not None:
            q, k = self.rope(q, pos), self.rope(k, pos)
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.attn_drop.p if self.training else 0.0)  # (B, H, N, d)
        return self.proj_drop(self.proj(y.transpose(1, 2).reshape(B, N, C)))
