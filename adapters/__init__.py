"""Backbone adapters, installed as ``primeify.adapters``."""

from __future__ import annotations

from collections.abc import Sequence

from torch import nn

from primeify.errors import BackboneMismatchError, InputError

from .base import Adapter, SurgeryAdapter, no_builtin_model, resolve_targets
from .common import WrongBackboneError
from .da3 import DA3Adapter
from .generic import GenericAdapter
from .pi3 import Pi3Adapter
from .vggt import VGGTAdapter
from .vggt_omega import VGGTOmegaAdapter

__all__ = ["Adapter", "SurgeryAdapter", "no_builtin_model", "resolve_targets", "get_adapter", "detect_adapter",
           "find_targets", "list_backbones", "register_adapter"]

# Detection tries them in this order; generic is never detected, only named.
_ADAPTERS: dict[str, SurgeryAdapter] = {
    adapter.name: adapter
    for adapter in (
        VGGTAdapter(),
        VGGTOmegaAdapter(),
        Pi3Adapter(),
        DA3Adapter(),
        GenericAdapter(),
    )
}


def register_adapter(adapter: SurgeryAdapter, *, replace: bool = False) -> SurgeryAdapter:
    """Add a backbone: ``adapter.name`` becomes a ``--backbone`` / ``wrap(model, backbone=...)`` name, and
    `detect_adapter` tries it before the generic adapter. An existing name is refused unless ``replace``.
    A `SurgeryAdapter` can be wrapped; an `Adapter` can also be built, run and measured by the commands."""
    if not isinstance(adapter, SurgeryAdapter) or not getattr(adapter, "name", None):
        raise TypeError(f"register_adapter needs an Adapter (or SurgeryAdapter) instance with a name, got {adapter!r}")
    if adapter.name in _ADAPTERS and not replace:
        raise ValueError(f"backbone {adapter.name!r} is already registered ({type(_ADAPTERS[adapter.name]).__name__}); "
                         "pass replace=True to override it")
    generic = _ADAPTERS.pop("generic")  # generic stays last: it is never detected, only named
    _ADAPTERS[adapter.name] = adapter
    _ADAPTERS["generic"] = generic
    return adapter


def list_backbones() -> list[str]:
    """Names accepted by ``wrap(model, backbone=...)`` and ``--backbone``."""
    return list(_ADAPTERS)


def get_adapter(name: str, *, preset: str | None = None) -> SurgeryAdapter:
    """The adapter called ``name``; a clear error listing the known ones otherwise.

    ``preset``: for ``da3`` only, the upstream preset its `build` gives a checkpoint file that does not name one.
    """
    if name not in _ADAPTERS:
        raise BackboneMismatchError(f"unknown backbone {name!r}; known: {', '.join(_ADAPTERS)}")
    if preset is None:
        return _ADAPTERS[name]
    if name != "da3":
        raise InputError(f"--preset names a Depth Anything 3 preset; --backbone {name} takes none")
    return DA3Adapter(preset=preset)


def detect_adapter(model: nn.Module) -> SurgeryAdapter:
    """The adapter whose backbone ``model`` is, from its module tree."""
    found = [adapter for adapter in _ADAPTERS.values() if adapter.detect(model)]
    if not found:
        known = [name for name in _ADAPTERS if name != "generic"]
        raise BackboneMismatchError(
            f"{type(model).__name__} is none of the known backbones ({', '.join(known) or 'none registered'}); "
            "for another model use backbone='generic' with config={'targets': [...module paths or re: patterns...]}"
        )
    return found[0]


def find_targets(model: nn.Module, backbone: str | SurgeryAdapter | None, targets: Sequence[str] | None = None, *,
                 default: Sequence[str] = ()) -> tuple[SurgeryAdapter, list[str]]:
    """The adapter of ``model`` and the module paths of the global attention that `primeify.wrap`,
    `primeify.inspect` and `primeify.merge_tokens` act on; ``model`` is not changed.

    Args:
        model: the model.
        backbone: an adapter, an adapter's name (`list_backbones`), or None to detect it from the module tree.
        targets: exact module paths or ``re:`` patterns (`resolve_targets`); when empty or None, ``default``.
        default: the paths to take when ``targets`` names none; when empty too, the adapter's own targets.

    Raises:
        BackboneMismatchError: an unknown name, or a model that is none of the known backbones or not of
            ``backbone`` (`SurgeryAdapter.check_model`).
        TargetNotFoundError: a path or pattern of ``targets`` matches no module.
        ValueError: no target is found.
    """
    if isinstance(backbone, SurgeryAdapter):
        adapter = backbone
    else:
        adapter = get_adapter(backbone) if backbone is not None else detect_adapter(model)
    try:
        adapter.check_model(model)
    except WrongBackboneError as exc:
        lookalike = _lookalike(model, adapter.name)
        if lookalike is None:
            raise
        raise exc.with_hint(f"it looks like a {lookalike} model: use backbone={lookalike!r}, or backbone=None to "
                            "detect it") from None
    paths = resolve_targets(model, targets) if targets else list(default) or adapter.targets(model)
    if not paths:
        raise ValueError(f"the {adapter.name} adapter found no target in {type(model).__name__}")
    return adapter, paths


def _lookalike(model: nn.Module, named: str) -> str | None:
    """The first other backbone, generic aside, that ``model`` is: what a model of the wrong backbone's name says."""
    return next((name for name, adapter in _ADAPTERS.items() if name not in (named, "generic") and adapter.detect(model)),
                None)
