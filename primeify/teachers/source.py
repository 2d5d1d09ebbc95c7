"""Which model a command works on, and how an artifact names it so that it can be found again.

In order: ``--weights`` pointing at a teacher folder (a ``card.json``) loads that trained teacher;
any other ``--weights`` is an upstream checkpoint built by the adapter; with no weights, the
backbone's shipped trained teacher; a backbone without one gets its tiny random-weight
configuration, said to be so. The record (``{"kind", ...}``) goes into an artifact's summary, and
`resolve_teacher` with ``record=`` rebuilds the very teacher the artifact was distilled from.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from torch import nn

from ..adapters import Adapter, SurgeryAdapter, no_builtin_model
from ..errors import InputNotFoundError, NoBuiltinModelError
from .card import describe_teacher, is_teacher_dir, load_teacher, shipped_teacher_dir

__all__ = ["resolve_teacher"]


def resolve_teacher(adapter: SurgeryAdapter, weights: str | Path | None = None, *, seed: int = 0,
                    record: dict[str, Any] | None = None) -> tuple[nn.Module, dict[str, Any]]:
    """The model (eval mode) and its record: ``kind`` "trained", "checkpoint" or "random", and a
    ``description`` for logs.

    Args:
        adapter: the backbone's adapter.
        weights: ``--weights`` as given (a teacher folder or an upstream checkpoint), or None.
        seed: the tiny random configuration's seed, where it is used.
        record: an artifact's teacher record; used when ``weights`` is None.
    """
    if not isinstance(adapter, Adapter):
        raise NoBuiltinModelError(no_builtin_model(adapter.name))
    if weights is None and record is not None:
        kind = record.get("kind", "random" if record.get("weights") is None else "checkpoint")
        if kind == "random":
            seed = record.get("tiny_seed") or 0
            return _random(adapter, seed)
        weights = record.get("weights")
        if kind == "trained" and weights is None:  # the shipped teacher
            return _shipped(adapter)
        if weights is None:
            raise InputNotFoundError("the artifact was distilled from a checkpoint it does not name; pass --weights")
    if weights is not None:
        if is_teacher_dir(weights):
            model, card = load_teacher(weights, adapter.name)
            return model, {**_trained(card), "weights": str(weights), "description": describe_teacher(card) + f" from {weights}"}
        preset = getattr(adapter, "preset", None) or (record or {}).get("preset")  # DA3: a file's preset
        model = (adapter.build(weights, preset=preset) if preset else adapter.build(weights)).eval()
        return model, {"kind": "checkpoint", "weights": str(weights), **({"preset": preset} if preset else {}),
                       "description": f"checkpoint {weights}" + (f" (preset {preset})" if preset else "")}
    if shipped_teacher_dir(adapter.name) is not None:
        return _shipped(adapter)
    return _random(adapter, seed)


def _shipped(adapter: Adapter) -> tuple[nn.Module, dict[str, Any]]:
    folder = shipped_teacher_dir(adapter.name)
    if folder is None:
        raise InputNotFoundError(f"this primeify ships no trained {adapter.name} teacher; pass --weights")
    model, card = load_teacher(folder, adapter.name)
    return model, {**_trained(card), "weights": None, "description": describe_teacher(card)}


def _trained(card: dict[str, Any]) -> dict[str, Any]:
    data = card["config"]["data"]
    return {"kind": "trained", "name": card["name"], "sha256": card["weights"]["sha256"],
            "resolution": [data["height"], data["width"]]}


def _random(adapter: Adapter, seed: int) -> tuple[nn.Module, dict[str, Any]]:
    model = adapter.tiny_model(seed).eval()
    return model, {"kind": "random", "tiny_seed": seed,
                   "description": f"tiny random-weight {adapter.name} (no trained teacher ships for it; its outputs "
                                  "mean nothing, so fidelity figures on it say little)"}
