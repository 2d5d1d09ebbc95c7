"""Helpers the backbone adapters share: finding submodules, naming a model in errors, flattening outputs."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from torch import Tensor, nn

from primeify.errors import BackboneMismatchError

if TYPE_CHECKING:  # base raises `mismatch_error`: at run time this module does not import it
    from .base import SurgeryAdapter

__all__ = ["find_submodules", "join_path", "describe_model", "WrongBackboneError", "mismatch_error", "flatten_outputs",
           "drop_disabled_heads"]

_GENERIC_HINT = "for another model use backbone='generic' with config={'targets': [...module paths or re: patterns...]}"


def find_submodules(model: nn.Module, predicate: Callable[[nn.Module], bool]) -> list[tuple[str, nn.Module]]:
    """(path, module) of every submodule of ``model`` (``model`` itself included, as "") that passes ``predicate``."""
    return [(name, module) for name, module in model.named_modules() if predicate(module)]


def join_path(prefix: str, name: str) -> str:
    """``prefix.name``, or ``name`` when the prefix is the root ("")."""
    return f"{prefix}.{name}" if prefix else name


def describe_model(model: nn.Module, limit: int = 8) -> str:
    """The class of ``model`` and its top-level children, for error messages."""
    children = [f"{name} ({type(child).__name__})" for name, child in model.named_children()]
    shown = ", ".join(children[:limit]) + (", ..." if len(children) > limit else "")
    return f"{type(model).__name__} with top-level children [{shown or 'none'}]"


class WrongBackboneError(BackboneMismatchError):
    """A model that is not of the backbone that was named (`mismatch_error`). Its hint says how to wrap any model; the
    registry, which alone knows the other backbones, raises it again naming the one the model is (`with_hint`)."""

    finding: str = ""  # the message without its hint

    def with_hint(self, hint: str) -> WrongBackboneError:
        """The same finding followed by ``hint``."""
        return _wrong_backbone(self.finding, hint)


def _wrong_backbone(finding: str, hint: str) -> WrongBackboneError:
    # `finding` as an attribute, not a constructor argument: an exception pickles (across processes) by its args
    error = WrongBackboneError(f"{finding}; {hint}")
    error.finding = finding
    return error


def mismatch_error(adapter: SurgeryAdapter, model: nn.Module, expected: str) -> WrongBackboneError:
    """The error for a model that is not of ``adapter``'s backbone: what was expected, what was found, what to do
    (wrap it as ``generic``; `find_targets` names the backbone it is instead, when it is a known one).

    Args:
        adapter: the adapter that was named.
        model: the model it was given.
        expected: what the adapter looks for in the module tree, in words.
    """
    finding = f"backbone {adapter.name!r} was named, but the model is {describe_model(model)} and holds no {expected}"
    return _wrong_backbone(finding, _GENERIC_HINT)


def flatten_outputs(outputs: Mapping[str, Any]) -> dict[str, Tensor]:
    """Every tensor in a (nested) output dict by name; list items get ``name.i`` keys (``pose_enc_list.0``)."""
    flat: dict[str, Tensor] = {}

    def visit(key: str, value: Any) -> None:
        if isinstance(value, Tensor):
            flat[key] = value
        elif isinstance(value, (list, tuple)):
            for i, item in enumerate(value):
                visit(f"{key}.{i}", item)
        elif isinstance(value, Mapping):
            for name, item in value.items():
                visit(f"{key}.{name}", item)

    for key, value in outputs.items():
        visit(key, value)
    return flat


def drop_disabled_heads(model: nn.Module, state: dict[str, Tensor]) -> dict[str, Tensor]:
    """``state`` without the keys of top-level heads that ``model`` was built without.

    Upstream models set a disabled head to None (``VGGT(enable_track=False).track_head is None``); a
    full checkpoint then loads strictly into the smaller model. Keys of attributes the model does not
    have at all stay, so a checkpoint of another backbone still fails with its unexpected keys.
    """
    return {key: value for key, value in state.items() if getattr(model, key.split(".", 1)[0], True) is not None}
