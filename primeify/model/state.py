"""A wrapped model's state: its `PrimeAttention` layers, what `primeify.wrap` leaves on it, and the module swap.

Surgery, artifacts and token merging all read it; it imports none of them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from torch import nn
from torch.utils.hooks import RemovableHandle

from ..errors import MergingError, NotWrappedError
from ..layers.attention import PrimeAttention
from ..layers.config import PrimeConfig

__all__ = ["WrapState", "prime_layers", "replace_module", "check_not_merged", "MERGE_STATE"]


@dataclass
class WrapState:
    """What `unwrap` and `save` need to know, kept on the model as ``model.primeify_state``."""

    backbone: str
    config: PrimeConfig
    requires_grad: dict[str, bool]
    hooks: list[RemovableHandle] = field(default_factory=list)  # the model's hooks wrap added; unwrap removes them


def prime_layers(model: nn.Module, *, required: bool = False) -> dict[str, PrimeAttention]:
    """The PrimeAttention layers of ``model`` by path, in module order (``required``: `NotWrappedError` if none)."""
    layers = {name: m for name, m in model.named_modules() if isinstance(m, PrimeAttention)}
    if required and not layers:
        raise NotWrappedError(f"{type(model).__name__} holds no PrimeAttention layer; call primeify.wrap(model) first")
    return layers


MERGE_STATE = "primeify_merge_state"  # what `primeify.merging.merge_tokens` leaves on a model it merged


def check_not_merged(model: nn.Module, action: str) -> None:
    """Raise `MergingError` if ``model`` holds token-merging layers, which ``action`` (say "wrapped") must not see:
    they move the layers they wrap one level down (``<target>.base``)."""
    if hasattr(model, MERGE_STATE):
        raise MergingError(f"{type(model).__name__} holds token-merging layers and cannot be {action} as it is: call "
                           "primeify.unmerge_tokens(model) first (and merge_tokens again after: merging goes around "
                           "the wrapped layers and has no weights)")


def replace_module(model: nn.Module, path: str, module: nn.Module) -> None:
    """Put ``module`` at ``path`` in ``model`` (the one way surgery, merging and the benchmarks swap layers)."""
    parent_path, _, name = path.rpartition(".")
    parent = model.get_submodule(parent_path) if parent_path else model
    setattr(parent, name, module)
