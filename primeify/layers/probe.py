"""Probe rows: what each cheap mode would cost a head, estimated from a few exact attention rows.

For a head with queries, keys and values q, k, v (N tokens), take R query rows spread evenly over the
sequence (every frame is hit; R is small, say 64), compute their exact attention over all N keys (R x N:
linear in N), and compare each row's exact output o_i = A_i V with what a cheap mode would give that row
(mean pooling, the surrogate, the strided mode: `PrimeAttention._probe` computes them).

A mode's estimated error is what it would change in the layer's output: the rows' squared error through the
head's columns of the output projection, ``sum_i ||(o_i - o'_i) W_h^T||^2``, over the rows' projected energy
summed over all heads of the layer, ``sum_h sum_i ||o_i W_h^T||^2``. So a head whose output the layer barely
uses costs little whatever its pattern, and the errors of all heads and layers share one scale: a budget of
0.01 lets a mode change about 1 % (in energy) of the layer's attention output on the rows probed. FlexPrefill
and MInference decide sparse patterns from sampled rows in the same spirit.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["probe_indices", "exact_rows", "projected_error"]


def probe_indices(tokens: int, rows: int, device: torch.device | str = "cpu") -> Tensor:
    """``rows`` token indices spread evenly over ``tokens`` (all of them when there are fewer), the first included."""
    if rows >= tokens:
        return torch.arange(tokens, device=device)
    return torch.linspace(0, tokens - 1, rows, device=device).round().long()


def exact_rows(q: Tensor, k: Tensor, v: Tensor, scale: float, rows: int) -> tuple[Tensor, Tensor, Tensor]:
    """The probe rows' indices (R,), their logits (B, H, R, N) and exact outputs (B, H, R, d), in float32, for
    q, k, v (B, H, N, d)."""
    index = probe_indices(q.shape[2], rows, q.device)
    logits = q[:, :, index].float() @ k.float().transpose(-1, -2) * scale  # (B, H, R, N): R rows, never N x N
    return index, logits, logits.softmax(dim=-1) @ v.float()


def projected_error(exact: Tensor, estimate: Tensor, proj_weight: Tensor) -> Tensor:
    """(B, H) error of ``estimate`` against the probe rows' ``exact`` outputs (B, H, R, d) through each head's
    columns of the output projection (C, H * d), over the layer's projected energy of the exact rows."""
    energy = _projected_energy(exact, proj_weight).sum(dim=1, keepdim=True)  # (B, 1): all heads of the layer
    return _projected_energy(exact - estimate.float(), proj_weight) / energy.clamp_min(1e-12)


def _projected_energy(t: Tensor, proj_weight: Tensor) -> Tensor:
    """Sum over rows of ||t_i W_h^T||^2 per (sample, head) for t (B, H, R, d); W_h the head's columns of W."""
    B, H, R, d = t.shape
    w = proj_weight.float().view(-1, H, d).transpose(0, 1)  # (H, C, d): head h's columns
    projected = t @ w.transpose(-1, -2).unsqueeze(0)  # (B, H, R, C)
    return projected.square().sum(dim=(-1, -2))
