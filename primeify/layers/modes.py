"""Compute modes: what each (sample, head) of a routed layer runs, their names and cost order, and what a policy's
``route`` returns (`primeify.layers.policy`)."""

from __future__ import annotations

import math
from enum import IntEnum
from typing import TYPE_CHECKING, Optional

import torch
from torch import Tensor

if TYPE_CHECKING:
    from .attention import PrimeAttention

__all__ = ["Mode", "MEAN", "SURROGATE", "EXACT", "STRIDED", "MODE_NAMES", "THREE_MODES", "COST_RANK", "BINARY",
           "PAPER_STAGE2", "PROBED", "Routing", "all_exact", "split_counts"]


class Mode(IntEnum):
    """A head's compute mode: the value of ``last_modes`` and of static plans, and for the paper's three modes an
    index into (B, H, 3) soft-routing weights. ``STRIDED`` (exact softmax of every query over a strided subset of
    the keys, `PrimeAttention`) came later, hence after ``EXACT``: values are not a cost order (`COST_RANK` is)."""

    MEAN = 0
    SURROGATE = 1
    EXACT = 2
    STRIDED = 3


MEAN, SURROGATE, EXACT, STRIDED = Mode.MEAN, Mode.SURROGATE, Mode.EXACT, Mode.STRIDED
MODE_NAMES = tuple(mode.name.lower() for mode in Mode)  # ("mean", "surrogate", "exact", "strided")
THREE_MODES = ("mean", "surrogate", "exact")  # the paper's: what routed and soft policies choose among
COST_RANK = {MEAN: 0, SURROGATE: 1, STRIDED: 2, EXACT: 3}  # cheapest first

# What a policy's `route` returns: the merged output (B, N, H, d) of the heads, or None for "run the original
# module"; the modes (B, H) int64; the saliencies (B, H) in the layer's units, or None where no router decided.
Routing = tuple[Optional[Tensor], Tensor, Optional[Tensor]]


def all_exact(layer: PrimeAttention, x: Tensor) -> Tensor:
    """Modes (B, H): every head of every sample exact."""
    return torch.full((x.shape[0], layer.num_heads), EXACT, dtype=torch.long, device=x.device)


BINARY = ("mean", "exact")  # the paper's binary-routing ablation: no surrogate
PAPER_STAGE2 = ("surrogate", "exact")  # the paper's stage-2 mixture: mean pooling comes in at export
PROBED = ("mean", "surrogate", "strided")  # the cheap modes a probe estimates, cheapest first: errors (B, H, 3)


def split_counts(num_heads: int, fractions: tuple[float, ...]) -> tuple[int, ...]:
    """Head counts per mode closest to ``fractions`` (in `Mode` order: mean, surrogate, exact[, strided]) by
    largest-remainder rounding; ties go to the cheaper mode."""
    raw = [f * num_heads for f in fractions]
    counts = [math.floor(x + 1e-9) for x in raw]
    remainders = sorted(range(len(raw)), key=lambda i: (-(raw[i] - counts[i]), COST_RANK[Mode(i)]))
    for i in remainders[: num_heads - sum(counts)]:
        counts[i] += 1
    return tuple(counts)
