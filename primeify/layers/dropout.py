"""Dropout drawn per sample: masks that are a function of a seed, not of the batch or of the global RNG.

Distillation draws each (sample, head) pair's surrogate dropout from a seed derived (`primeify.seeds`) from
(run seed, stage, micro-batch, dataset index, layer, head). A batch split over processes then drops out exactly
as it does on one process, and a resumed run as an uninterrupted one, whatever the global RNG holds.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = ["seeded_dropout"]


def seeded_dropout(x: Tensor, p: float, seeds: Sequence[int]) -> Tensor:
    """Inverted dropout of ``x`` (P, ...) where row i's mask is drawn from ``seeds[i]`` alone, on x's device."""
    if p == 0.0:
        return x
    draws = [torch.rand(x.shape[1:], generator=torch.Generator(x.device).manual_seed(seed), device=x.device)
             for seed in seeds]
    keep = torch.stack(draws) >= p  # (P, ...), each element kept with probability 1 - p
    return x * keep / (1.0 - p)
