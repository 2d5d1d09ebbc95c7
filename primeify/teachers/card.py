"""A trained teacher on disk: ``model.safetensors`` and ``card.json``, checked against each other on load.

The card holds the configuration the model is built from, how it was trained (command, seed,
steps, wall time), the held-out scene seeds and the accuracy measured on them, the attention
structure, and for the weights file its SHA-256, dtype and every tensor's shape. Loading refuses a
file whose checksum, tensor names or shapes differ from the card's, or a card that is not one, and
says which. Weights are stored in float16 (half the size; every accuracy on the card is measured
on the stored weights) and loaded into a float32 model.
"""

from __future__ import annotations

import hashlib
import json
from importlib import resources
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from ..errors import TeacherError
from ..version import __version__
from .config import TEACHER_NAMES, build_model, saved_teacher_config

__all__ = ["CARD_NAME", "WEIGHTS_NAME", "FORMAT", "save_teacher", "read_card", "load_teacher", "shipped_teacher_dir",
           "pretrained", "is_teacher_dir", "describe_teacher"]

CARD_NAME, WEIGHTS_NAME, FORMAT = "card.json", "model.safetensors", "primeify-teacher"
_STORED_DTYPE = torch.float16


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def save_teacher(model: nn.Module, cfg: dict[str, Any], folder: str | Path, card: dict[str, Any]) -> Path:
    """Write ``model``'s weights (float16) and a card (``card`` plus the weights' description) into ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().to("cpu", _STORED_DTYPE if v.is_floating_point() else v.dtype).contiguous()
             for k, v in model.state_dict().items()}
    tmp = folder / f".{WEIGHTS_NAME}.tmp"
    save_file(state, tmp, metadata={"format": FORMAT})
    tmp.chmod(0o644)  # package data, readable by everyone like the rest of the folder
    tmp.replace(folder / WEIGHTS_NAME)
    full = {"format": FORMAT, "format_version": 1, "primeify_version": __version__, "name": cfg["name"],
            "backbone": cfg["backbone"], "config": cfg, **card,
            "weights": {"file": WEIGHTS_NAME, "dtype": str(_STORED_DTYPE).removeprefix("torch."),
                        "sha256": _sha256(folder / WEIGHTS_NAME), "bytes": (folder / WEIGHTS_NAME).stat().st_size,
                        "parameters": sum(v.numel() for v in state.values()),
                        "tensors": {k: list(v.shape) for k, v in state.items()}}}
    (folder / CARD_NAME).write_text(json.dumps(full, indent=2) + "\n")
    return folder


def is_teacher_dir(path: str | Path) -> bool:
    """Whether ``path`` is a folder holding a teacher card."""
    return (Path(path) / CARD_NAME).is_file()


def read_card(folder: str | Path) -> dict[str, Any]:
    """The card of the teacher in ``folder``, checked to be one."""
    path = Path(folder) / CARD_NAME
    if not path.is_file():
        raise TeacherError(f"{folder} holds no {CARD_NAME}: not a primeify teacher folder "
                           "(train one with `primeify teacher train`)")
    try:
        card = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise TeacherError(f"{path} is damaged ({exc}); restore it or retrain the teacher") from exc
    missing = [k for k in ("format", "backbone", "config", "weights") if not isinstance(card, dict) or k not in card]
    if missing or card.get("format") != FORMAT:
        found = card.get("format") if isinstance(card, dict) else None
        raise TeacherError(f"{path} is not a primeify teacher card (format {found!r}, "
                           f"missing {', '.join(missing) or 'nothing'}); restore it or retrain the teacher")
    return card


def load_teacher(folder: str | Path, backbone: str | None = None) -> tuple[nn.Module, dict[str, Any]]:
    """The teacher of ``folder`` (float32, eval mode) and its card, after every check.

    Raises:
        TeacherError: the card is missing, damaged or of another backbone; the weights file is missing,
            its checksum differs from the card's, or its tensors do not match the card or the model.
    """
    folder = Path(folder)
    card = read_card(folder)
    if backbone is not None and card["backbone"] != backbone:
        raise TeacherError(f"{folder} holds a {card['backbone']} teacher ({card.get('name')}), not a {backbone} one; "
                           f"use --backbone {card['backbone']}")
    path = folder / card["weights"]["file"]
    if not path.is_file():
        raise TeacherError(f"{path} is missing: the teacher's weights file named by its card")
    digest = _sha256(path)
    if digest != card["weights"]["sha256"]:
        raise TeacherError(f"{path} is damaged or was replaced: its SHA-256 {digest[:12]}... differs from the card's "
                           f"{card['weights']['sha256'][:12]}...; restore the file or retrain the teacher")
    try:
        state = load_file(path)
    except Exception as exc:  # safetensors raises its own error types for a bad header
        raise TeacherError(f"{path} is not a readable safetensors file ({exc})") from exc
    shapes = {k: list(v.shape) for k, v in state.items()}
    if shapes != card["weights"]["tensors"]:
        odd = sorted(set(shapes) ^ set(card["weights"]["tensors"])) or \
            [k for k in shapes if shapes[k] != card["weights"]["tensors"][k]]
        raise TeacherError(f"{path} does not match its card: tensors differ ({', '.join(odd[:4])})")
    try:
        cfg = saved_teacher_config(card["config"], card["backbone"], f"{folder / CARD_NAME} config")
    except ValueError as exc:
        raise TeacherError(str(exc)) from exc
    model = build_model(cfg)
    expected = {k: list(v.shape) for k, v in model.state_dict().items()}
    if expected != shapes:
        odd = sorted(set(shapes) ^ set(expected)) or [k for k in shapes if shapes[k] != expected[k]]
        raise TeacherError(f"{path} does not fit the model its card describes: {', '.join(odd[:4])}")
    model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state.items()})
    return model.eval(), card


def shipped_teacher_dir(backbone: str) -> Path | None:
    """The folder of ``backbone``'s trained teacher shipped with primeify, or None when it has none."""
    name = TEACHER_NAMES.get(backbone)
    if name is None:
        return None
    folder = Path(str(resources.files("primeify.teachers").joinpath("weights", name)))
    return folder if (folder / CARD_NAME).is_file() else None


def pretrained(backbone: str) -> nn.Module:
    """``backbone``'s shipped trained teacher (float32, eval mode): ``primeify.teachers.pretrained("vggt")``."""
    folder = shipped_teacher_dir(backbone)
    if folder is None:
        shipped = [b for b in TEACHER_NAMES if shipped_teacher_dir(b) is not None]
        raise TeacherError(f"no trained {backbone} teacher ships with primeify; trained teachers ship for "
                           f"{', '.join(shipped) or 'no backbone'}")
    return load_teacher(folder, backbone)[0]


def describe_teacher(card: dict[str, Any], views: str = "8") -> str:
    """One line for logs: "trained synthetic teacher vggt-s, held-out AUC@30 = 0.61, AbsRel = 0.09 (8 views)"."""
    row = (card.get("accuracy") or {}).get("views", {}).get(views, {}).get("teacher")
    scores = f", held-out AUC@30 = {row['auc@30']:.3f}, depth AbsRel = {row['abs_rel_seq']:.3f} ({views} views)" if row else ""
    return f"trained synthetic teacher {card.get('name')}{scores}"
