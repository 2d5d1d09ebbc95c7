"""`TunedProjections`: the routed path's own copy of a layer's q/k/v and output projections.

Distillation may tune the projections that the routed heads use (``distill.stage2.train_exact_projections``, in
stage 2). Tuning ``base.qkv`` in place would change the original model: the ``exact`` policy, `primeify.unwrap`
and the artifact's fingerprint all rest on ``base`` being the original, so the tuned weights live here, and
only the routed path reads them (through `TunedProjections.view`). Like every weight primeify trains they are
float32 masters whatever the base dtype, as peft keeps its adapters: each call casts its input up and its
output back to the input's dtype.
"""

from __future__ import annotations

import copy
from typing import Any, cast

from torch import Tensor, nn

__all__ = ["TunedProjections"]

PROJECTIONS = ("qkv", "proj")


class TunedProjections(nn.Module):
    """Float32 copies of ``base.qkv`` and ``base.proj``, made once; ``base`` itself is never changed.

    Args:
        base: the original attention module (the spec has checked that it has ``qkv`` and ``proj``).
    """

    def __init__(self, base: nn.Module) -> None:
        super().__init__()
        self.qkv = copy.deepcopy(cast(nn.Module, base.qkv)).float()
        self.proj = copy.deepcopy(cast(nn.Module, base.proj)).float()
        self.requires_grad_(False)  # like base: trainable once distillation asks (surgery freezes all but its own)

    @property
    def trainable_parameter_names(self) -> tuple[str, ...]:
        """``qkv.weight``, ``qkv.bias``, ``proj.weight``, ``proj.bias``: those the copied modules have."""
        return tuple(name for name, _ in self.named_parameters())

    def view(self, base: nn.Module) -> "_RoutedBase":
        """``base`` as the attention spec reads it, with these projections in place of its own."""
        return _RoutedBase(base, self)


class _RoutedBase:
    """Attribute reads of ``base``, except ``qkv`` and ``proj``: the tuned copies, run in the input's dtype.

    A plain object, not a module: ``base``'s weights stay registered once, under the layer's ``base``. An
    adapter's spec (``spec.qkv(view, x, call)``, ``spec.project(view, y)``) then computes exactly as on ``base``,
    norms, RoPE and masked biases included."""

    def __init__(self, base: nn.Module, tuned: TunedProjections) -> None:
        self._base, self._tuned = base, tuned

    def __getattr__(self, name: str) -> Any:
        if name in PROJECTIONS:
            module = cast(nn.Module, getattr(self._tuned, name))
            return lambda x: _in_dtype_of(module, x)
        return getattr(self._base, name)


def _in_dtype_of(module: nn.Module, x: Tensor) -> Tensor:
    """``module(x)`` on its float32 weights, returned in x's dtype (bfloat16 tokens stay bfloat16)."""
    weight = cast(Tensor, getattr(module, "weight"))
    return module(x.to(weight.dtype)).to(x.dtype)
