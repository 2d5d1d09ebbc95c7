"""Where a teacher run starts from (``train.init``): another trained teacher's weights instead of its seed's.

A teacher of the same backbone and model configuration gives every tensor (a run that goes on training it). A Pi3
teacher gives a VGGT run its trunk: the twins share one, as upstream's two models do (a DINOv2-style encoder, then
frame / global attention pairs over ``[5 special tokens, patches]`` per frame with 2D RoPE at (row + 1, col + 1)),
so Pi3's ``encoder`` becomes VGGT's ``aggregator.patch_embed``, its ``decoder.{2i}`` / ``decoder.{2i+1}`` the
aggregator's ``frame_blocks.{i}`` / ``global_blocks.{i}``, and its five register tokens VGGT's camera token and four
registers (for the first frame and the others alike). VGGT's camera, depth and point heads start from the seed.
Upstream VGGT starts from a pretrained DINOv2 encoder in the same way; no pretrained encoder can be downloaded here,
and pi3-s is a trunk that already compares views.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from torch import Tensor

from ..errors import TeacherError
from .card import is_teacher_dir, load_teacher, read_card, shipped_teacher_dir
from .config import TEACHER_NAMES, saved_teacher_config

__all__ = ["pi3_to_vggt", "init_folder", "initial_weights", "init_record"]

# The model keys that must agree for a Pi3 trunk to fit a VGGT aggregator.
_TRUNK_KEYS = ("embed_dim", "num_heads", "depth", "encoder_depth", "stem_convs", "patch_embed")


def pi3_to_vggt(state: dict[str, Tensor]) -> dict[str, Tensor]:
    """A Pi3 twin's state dict -> the VGGT twin's aggregator tensors it fills (see the module docstring)."""
    out: dict[str, Tensor] = {}
    for key, value in state.items():
        if key.startswith("encoder."):
            out["aggregator.patch_embed." + key.removeprefix("encoder.")] = value
        elif key.startswith("decoder."):
            index, rest = key.removeprefix("decoder.").split(".", 1)
            kind = "frame_blocks" if int(index) % 2 == 0 else "global_blocks"  # Pi3's decoder alternates by parity
            out[f"aggregator.{kind}.{int(index) // 2}.{rest}"] = value
    reg = state["register_token"]  # (1, 1, 5, C): [camera, 4 registers] in VGGT's token order
    out["aggregator.camera_token"] = reg[:, :, :1].expand(1, 2, 1, -1).clone()  # (1, 2, 1, C): first frame, others
    out["aggregator.register_token"] = reg[:, :, 1:].expand(1, 2, -1, -1).clone()  # (1, 2, 4, C)
    return out


def init_folder(value: str) -> Path:
    """The teacher folder ``train.init`` names: a folder with a card, or a shipped teacher's name (``pi3-s``).

    Raises:
        TeacherError: ``value`` is neither (the shipped names listed).
    """
    if is_teacher_dir(value):
        return Path(value)
    shipped = {name: folder for b, name in TEACHER_NAMES.items() if (folder := shipped_teacher_dir(b)) is not None}
    if value in shipped:
        return shipped[value]
    if Path(value).exists() or "/" in value:
        read_card(value)  # raises, saying what the folder lacks
    raise TeacherError(f"train.init: {value!r} is neither a teacher folder nor the name of a shipped teacher "
                       f"({', '.join(shipped)}); give a folder with a card.json, or one of those names")


def initial_weights(cfg: dict[str, Any], target: dict[str, Tensor]) -> dict[str, Tensor]:
    """The tensors of ``train.init`` for a model of ``cfg`` whose state dict is ``target``: all of them from a teacher
    of the same configuration, the trunk from a Pi3 teacher for VGGT.

    Raises:
        TeacherError: the folder is not a sound teacher, its backbone cannot start this one, or its architecture
            differs (each differing ``model.*`` key named, with both values).
    """
    path, backbone = init_folder(cfg["train"]["init"]), cfg["backbone"]
    card = read_card(path)
    source = card["backbone"]
    if source != backbone and (source, backbone) != ("pi3", "vggt"):
        raise TeacherError(f"train.init: {path} holds a {source} teacher ({card.get('name')}), which cannot start a "
                           f"{backbone} one; give a {backbone} teacher, or a pi3 one for vggt")
    model, card = load_teacher(path, source)
    theirs = saved_teacher_config(card["config"], source)["model"]
    keys = _TRUNK_KEYS if source != backbone else tuple(cfg["model"])
    differ = [f"model.{k}: {theirs.get(k)!r} there, {cfg['model'][k]!r} here" for k in keys
              if theirs.get(k) != cfg["model"][k]]
    if differ:
        raise TeacherError(f"train.init: {path} is a teacher of another architecture ({'; '.join(differ)}); start "
                           "from a teacher of this model configuration, or give its model.* values")
    state = model.state_dict()
    weights = state if source == backbone else pi3_to_vggt(state)
    odd = [k for k, v in weights.items() if k not in target or target[k].shape != v.shape]
    if odd:  # the configuration check above should make this unreachable
        raise TeacherError(f"train.init: {path}'s tensors do not fit this model: {', '.join(odd[:4])}")
    return weights


def init_record(path: str, weights: dict[str, Tensor], target: dict[str, Tensor]) -> dict[str, Any]:
    """What a run started from, for its card: the folder or shipped name as given, the teacher's name, backbone,
    weights' SHA-256 and command, how many of the model's tensors it gave, and what that teacher started from in turn
    (``init``, when it did: the card holds the whole chain of commands)."""
    card = read_card(init_folder(path))
    training = card.get("training", {})
    record = {"path": path, "name": card.get("name"), "backbone": card["backbone"], "sha256": card["weights"]["sha256"],
              "command": training.get("command"), "tensors": f"{len(weights)} of {len(target)}"}
    if training.get("init"):
        record["init"] = training["init"]
    return record
