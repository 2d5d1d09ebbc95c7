"""The learning-rate schedule of the distiller and the teacher trainer: linear warm-up, then cosine decay to 0."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

__all__ = ["warmup_cosine", "warmup_cosine_factor"]


def warmup_cosine_factor(warmup: int, total: int) -> Callable[[int], float]:
    """Step s -> ``min(1, (s + 1) / warmup) * (1 + cos(pi * min(s, total) / total)) / 2``."""
    def factor(step: int) -> float:
        ramp = min(1.0, (step + 1) / max(1, warmup))
        return ramp * 0.5 * (1 + math.cos(math.pi * min(step, total) / max(1, total)))

    return factor


def warmup_cosine(optimizer: torch.optim.Optimizer, warmup: int, total: int) -> torch.optim.lr_scheduler.LambdaLR:
    """Scale the learning rate of step s by `warmup_cosine_factor`."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, warmup_cosine_factor(warmup, total))
