"""Probe rows: what each cheap mode would cost a head, estimated from a few exact attention rows.

For a head with queries, keys and values q, k, v (N tokens), take R query rows spread evenly over the
sequence (every frame is hit; R is small, say 64), compute their exact attention over all N keys (R x N:
linear in N), and compare each row's exact output o_i = A_i V with what a cheap mode would give that row:

- ``mean``: the mean of V, the same for every row;
- ``strided``: exact softmax over every ``stride``-th key only, each kept key's weight multiplied by ``stride``
  (a log(stride) bias) for the keys it stands for.

The estimate of a mode's error is the rows' squared error through the head's slice of the output projection
(what the head's change adds to the layer's output), ``sum_i ||(o_i - o'_i) W_h^T||^2 / R``, and the same
divided by the rows' own projected energy (``relative``). FlexPrefill and MInference decide sparse patterns
from such sampled rows in the same spirit.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["probe_indices", "exact_rows", "projected_error", "probe_errors", "CHEAP_MODES"]

CHEAP_MODES = ("mean", "strided")


def probe_indices(tokens: int, rows: int, device: torch.device | str = "cpu") -> Tensor:
    """``rows`` token indices spread evenly over ``tokens`` (all of them when there are fewer), the first included."""
    if rows >= tokens:
        return torch.arange(tokens, device=device)
    return torch.linspace(0, tokens - 1, rows, device=device).round().long()


def exact_rows(q: Tensor, k: Tensor, v: Tensor, scale: float, rows: int) -> tuple[Tensor, Tensor, Tensor]:
    """The probe rows' indices (R,), their logits (B, H, R, N) and exact outputs (B, H, R, d), in float32."""
    index = probe_indices(q.shape[2], rows, q.device)
    logits = q[:, :, index].float() @ k.float().transpose(-1, -2) * scale  # (B, H, R, N): R rows, never N x N
    return index, logits, logits.softmax(dim=-1) @ v.float()


def projected_error(exact: Tensor, estimate: Tensor, proj_weight: Tensor | None) -> Tensor:
    """(B, H) squared error of ``estimate`` against the probe rows' ``exact`` outputs (B, H, R, d) through each head's
    columns of the output projection, over the rows' own projected energy."""
    energy = _projected_energy(exact, proj_weight)
    return _projected_energy(exact - estimate.float(), proj_weight) / energy.clamp_min(1e-12)


@torch.no_grad()
def probe_errors(q: Tensor, k: Tensor, v: Tensor, scale: float, proj_weight: Tensor | None = None, *,
                 rows: int = 64, stride: int = 4) -> dict[str, Tensor]:
    """Estimated errors of each cheap mode per (sample, head), from exact attention at ``rows`` probe rows.

    Args:
        q, k, v: (B, H, N, d) of one layer (after q/k norm and RoPE).
        scale: the softmax scale.
        proj_weight: (C, H * d) the output projection's weight; None: the errors in head space.
        rows: probe rows per head.
        stride: the key stride of the ``strided`` mode.

    Returns:
        ``{mode: (B, H)}`` projected squared errors, ``{f"{mode}_relative": (B, H)}`` the same over the rows'
        projected energy, float32.
    """
    N = v.shape[2]
    _, logits, exact = exact_rows(q, k, v, scale, rows)
    vf = v.float()
    kept = torch.arange(0, N, stride, device=q.device)
    strided = (logits[..., kept] + math.log(stride)).softmax(dim=-1) @ vf[:, :, kept]  # (B, H, R, d)
    estimates = {"mean": vf.mean(dim=2, keepdim=True).expand_as(exact), "strided": strided}
    out: dict[str, Tensor] = {}
    energy = _projected_energy(exact, proj_weight)
    for mode, estimate in estimates.items():
        error = _projected_energy(exact - estimate, proj_weight)  # (B, H)
        out[mode], out[f"{mode}_relative"] = error, error / energy.clamp_min(1e-12)
    return out


def _projected_energy(t: Tensor, proj_weight: Tensor | None) -> Tensor:
    """Mean over rows of ||t_i W_h^T||^2 per (sample, head) for t (B, H, R, d); W_h the head's columns of W."""
    B, H, R, d = t.shape
    if proj_weight is None:
        return t.square().sum(-1).mean(-1)
    w = proj_weight.float().view(-1, H, d).transpose(0, 1)  # (H, C, d): head h's columns
    projected = t @ w.transpose(-1, -2).unsqueeze(0)  # (B, H, R, C)
    return projected.square().sum(-1).mean(-1)
