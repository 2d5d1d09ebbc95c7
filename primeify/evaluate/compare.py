"""Teacher against Prime, written once: `convert`'s held-out report, `eval` and the fidelity table use it.

The teacher is the wrapped model under the ``exact`` policy, where every wrapped layer calls its
original module, so one model holds both and no second copy of the weights is needed. A pass runs
the model under one policy and keeps its outputs, each wrapped layer's output and the heads per mode.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from ..layers.modes import MODE_NAMES
from ..merging.merging import merged_layers
from ..model.surgery import mode_counts, prime_layers, temporary_policy

__all__ = ["Pass", "run_under", "output_errors", "relative_error", "add_counts", "heads_per_mode"]


@dataclass
class Pass:
    """One forward of a wrapped model under one policy.

    Attributes:
        outputs: the adapter's outputs (``forward(model, images)``).
        layers: each wrapped layer's output tokens, by path.
        modes: heads per mode (``mean``, ``surrogate``, ``exact``) of each wrapped layer, by path.
    """

    outputs: dict[str, Tensor]
    layers: dict[str, Tensor]
    modes: dict[str, dict[str, int]]


@torch.no_grad()
def run_under(forward: Callable[[nn.Module, Tensor], dict[str, Tensor]], model: nn.Module, images: Tensor,
              policy: str, **kwargs: Any) -> Pass:
    """``forward(model, images)`` with every wrapped layer under ``policy`` (its previous one restored after).

    Each layer's output is taken where the model calls it: around token merging where the model is merged (the
    unmerged tokens, comparable with an unmerged pass's), keyed by the original module's path either way.
    """
    layers: dict[str, nn.Module] = {**(merged_layers(model) or prime_layers(model))}
    captured: dict[str, Tensor] = {}
    hooks = [layer.register_forward_hook(lambda m, a, out, p=path: captured.__setitem__(p, out))
             for path, layer in layers.items()]
    try:
        with temporary_policy(model, policy, **kwargs):
            outputs = forward(model, images)
            modes = mode_counts(model)
    finally:
        for hook in hooks:
            hook.remove()
    return Pass(outputs, captured, modes)


def relative_error(pred: Tensor, ref: Tensor) -> float:
    """||pred - ref|| / ||ref||."""
    return float((pred.float() - ref.float()).norm() / ref.float().norm().clamp_min(1e-12))


def output_errors(prime: dict[str, Tensor], teacher: dict[str, Tensor]) -> dict[str, float]:
    """The relative error of each floating-point output (the echoed ``images`` aside)."""
    return {k: relative_error(prime[k], v) for k, v in teacher.items()
            if v.is_floating_point() and k != "images" and k in prime}


def add_counts(total: dict[str, dict[str, int]], modes: dict[str, dict[str, int]]) -> dict[str, dict[str, int]]:
    """``total`` with a pass's heads per mode added, layer by layer (in place; returned for chaining)."""
    for path, counts in modes.items():
        row = total.setdefault(path, dict.fromkeys(MODE_NAMES, 0))
        for mode in MODE_NAMES:
            row[mode] += counts[mode]
    return total


def heads_per_mode(modes: dict[str, dict[str, int]]) -> dict[str, int]:
    """Heads per mode summed over every layer of ``modes`` (a pass's, or `add_counts`' totals)."""
    return {mode: sum(layer[mode] for layer in modes.values()) for mode in MODE_NAMES}
