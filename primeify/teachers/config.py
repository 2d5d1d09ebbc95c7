"""Teacher configurations: which architecture, at what size, trained how, on which scenes.

A configuration has the same shape for every teacher (``model``, ``data``, ``train``, ``loss``),
validated like the distillation recipes (`primeify.pipeline.recipe`): every problem at once with its dotted
path, unknown keys with the closest valid one. ``model`` differs per backbone. The defaults below are
the shipped teachers' own configurations; ``key=value`` overrides go through the same validator.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from pathlib import Path
from typing import Any, cast

import yaml
from torch import nn

from ..pipeline.recipe import Field, RecipeError, merge, parse_overrides, validate_schema

__all__ = ["TEACHER_NAMES", "teacher_config", "saved_teacher_config", "load_teacher_config", "dump_teacher_config",
           "scene_options", "build_model"]

# The shipped trained teacher of each backbone.
TEACHER_NAMES = {"vggt": "vggt-s", "pi3": "pi3-s"}

_MODEL = {
    "vggt": {
        "embed_dim": Field(int, 192, minimum=8),
        "num_heads": Field(int, 6, minimum=1),
        "depth": Field(int, 6, minimum=1),  # frame/global block pairs
        "camera_trunk_depth": Field(int, 3, minimum=1),
        "camera_fl_act": Field(str, "exp", choices=("relu", "exp")),  # the field of view's activation
        "patch_embed": Field(str, "conv_stem_pos", choices=("conv", "conv_stem", "conv_stem_pos")),  # primeify.twins.stem
        "stem_convs": Field(int, 1, minimum=1),  # 3 x 3 convolutions of the stem at half resolution
        "encoder_depth": Field(int, 0, minimum=0),  # DINOv2-style blocks over the stem's tokens (Pi3's encoder)
        "dense_refine": Field(int, 0, minimum=0),  # channels per pixel into primeify.twins.refine (0: linear heads)
        "camera_patch_mean": Field(bool, False),  # the camera head also reads the mean patch token
    },
    "pi3": {
        "embed_dim": Field(int, 192, minimum=8),
        "num_heads": Field(int, 6, minimum=1),
        "depth": Field(int, 6, minimum=1),  # frame/global block pairs: decoder of 2 * depth blocks
        "encoder_depth": Field(int, 2, minimum=1),
        "head_dim": Field(int, 96, minimum=8),
        "head_heads": Field(int, 3, minimum=1),
        "patch_embed": Field(str, "conv_stem", choices=("conv", "conv_stem", "conv_stem_pos")),
        # 4: three residual convolutions more than the plain stem; pi3-s's depth and poses both came in sooner
        "stem_convs": Field(int, 4, minimum=1),
        "dense_refine": Field(int, 0, minimum=0),
        "dense_skip": Field(bool, False),  # the refinement also reads the stem's half-resolution features
    },
}

# Correspondence supervision of global attention (`primeify.teachers.matching`); 0: off, as the shipped teachers.
_MATCH = {"match": Field(float, 0.0, minimum=0.0), "match_heads": Field(int, 1, minimum=1)}

_LOSS = {
    "vggt": {
        "camera": Field(float, 1.0, minimum=0.0),
        "camera_rotation": Field(float, 1.0, minimum=0.0),  # the quaternion's weight inside the camera loss
        "depth": Field(float, 1.0, minimum=0.0),
        "points": Field(float, 1.0, minimum=0.0),  # world points (the point head)
        # the gradient-matching term is L1: at 1.0 it pulled the linear dense heads to flat depth maps
        "gradient": Field(float, 0.1, minimum=0.0),
        "conf_alpha": Field(float, 0.2, minimum=0.0),
        "log_depth": Field(bool, True),  # regress log depth: relative errors, as AbsRel counts them
        "camera_pairs": Field(float, 0.0, minimum=0.0),  # the relative poses of all view pairs, as Pi3's camera loss
        **_MATCH,
    },
    "pi3": {
        "camera": Field(float, 5.0, minimum=0.0),  # relative-pose errors are small numbers: weigh them up
        "points": Field(float, 1.0, minimum=0.0),  # local points, scale-aligned
        "conf": Field(float, 0.1, minimum=0.0),
        "gradient": Field(float, 1.0, minimum=0.0),
        # every view's points carried into the first view's frame by the predicted poses (relative errors)
        "global_points": Field(float, 0.0, minimum=0.0),
        **_MATCH,
    },
}


# vggt-s starts with a camera phase, and its training cameras' aims turn (a rotation then moves the image, not only
# the parallax between objects): trained without either, its poses stayed at the training set's mean.
_PHASE_STEPS = {"vggt": 2000, "pi3": 0}
_PAN_MAX = {"vggt": 60.0, "pi3": 0.0}
# Poses are learnt late, after the local geometry (pi3-s's relative poses start to fall only after about 2000 steps):
# 4000 full-loss steps left both teachers' poses still improving (AUC@30 at 8 views 0.150 and 0.258 at 4000 steps).
_TRAIN_STEPS = {"vggt": 6000, "pi3": 10000}
# pi3-s sees 70 x 84 images (30 patches a frame, 48 at 84 x 112): 10000 steps take about the time 7000 took at 84 x 112.
_IMAGE_SIZE = {"vggt": (84, 112), "pi3": (70, 84)}
# Keys added after the first teachers were trained, with the value a configuration saved without them trained with.
_PREDATED: dict[str, dict[str, Any]] = {"data": {"pan_min": 0.0, "pan_max": 0.0}, "camera_phase": {"steps": 0},
                                        "model": {"stem_convs": 1}}


def _schema(backbone: str) -> dict[str, Any]:
    return {
        "version": Field(int, 1, choices=(1,)),
        "name": Field(str, TEACHER_NAMES[backbone]),
        "backbone": Field(str, backbone, choices=tuple(TEACHER_NAMES)),
        "model": _MODEL[backbone],
        "data": {
            "height": Field(int, _IMAGE_SIZE[backbone][0], minimum=14),
            "width": Field(int, _IMAGE_SIZE[backbone][1], minimum=14),
            "min_views": Field(int, 2, minimum=2),
            "max_views": Field(int, 10, minimum=2),
            "pan_min": Field(float, 0.0, minimum=0.0),  # how far the cameras' aim turns (degrees, SyntheticScenes)
            "pan_max": Field(float, _PAN_MAX[backbone], minimum=0.0),
            "shuffle_views": Field(bool, False),  # training views in a random order along the arc (SyntheticScenes)
            "batch_size": Field(int, 2, minimum=1),
            "seed": Field(int, 0, minimum=0),  # training scenes: SyntheticScenes(seed=0), index = step * batch + i
            "held_out_seed": Field(int, 1, minimum=0),  # a different seed: scene-disjoint from training
            # 64: a scene's AbsRel varies by about 0.05 around the mean, so 16 scenes left it uncertain by +-0.013
            "held_out_scenes": Field(int, 64, minimum=1),
        },
        "train": {
            # a trained teacher to start from, a folder or a shipped teacher's name (None: ``seed``'s initialisation): one
            # of this configuration gives every tensor, a pi3 one a vggt run its trunk (`primeify.teachers.transfer`)
            "init": Field(str, None, nullable=True),
            "steps": Field(int, _TRAIN_STEPS[backbone], minimum=1),
            "lr": Field(float, 1e-3, minimum=0.0),
            # the camera head's own peak after the camera phase (None: ``lr``); its warm-up and cosine are ``lr``'s
            "camera_lr": Field(float, None, minimum=0.0, nullable=True),
            "weight_decay": Field(float, 0.05, minimum=0.0),
            "warmup_steps": Field(int, 300, minimum=0),
            "max_grad_norm": Field(float, 1.0, minimum=0.0, nullable=True),
            "seed": Field(int, 0),
            "mixed_precision": Field(str, "no", choices=("no", "bf16")),
            "checkpoint_every": Field(int, 100, minimum=1),
            "keep_checkpoints": Field(int, 2, minimum=1),
            "log_every": Field(int, 10, minimum=1),
            # held-out scores every ``eval_every`` steps into ``train/held_out.jsonl`` (0: none); the weights are those
            # of a run without them
            "eval_every": Field(int, 0, minimum=0),
            "eval_views": Field(int, 8, minimum=2),
            "eval_scenes": Field(int, 8, minimum=1),
        },
        # Camera loss alone for the first ``steps`` steps, on fewer views and at its own schedule, then ``train``'s
        # steps with every loss and a fresh optimizer: from scratch the dense losses are learnt first and the poses
        # stay at the training set's mean; a camera-only start learns them from the images (0 steps: no phase).
        "camera_phase": {
            "steps": Field(int, _PHASE_STEPS[backbone], minimum=0),
            "lr": Field(float, 3e-4, minimum=0.0),
            "warmup_steps": Field(int, 100, minimum=0),
            "max_views": Field(int, 4, minimum=2),
        },
        "loss": _LOSS[backbone],
    }


def teacher_config(backbone: str, overrides: Sequence[str] = (), raw: dict[str, Any] | None = None,
                   source: str = "teacher configuration") -> dict[str, Any]:
    """The validated configuration of ``backbone``'s teacher: defaults, then ``raw``, then ``overrides``.

    Raises:
        RecipeError: every problem, each with its dotted path (unknown keys, wrong types, ranges).
    """
    if backbone not in TEACHER_NAMES:
        raise RecipeError([f"backbone: {backbone!r} has no teacher configuration; allowed: "
                           f"{', '.join(TEACHER_NAMES)}"], source)
    extra = parse_overrides(overrides)
    if "backbone" in extra and extra["backbone"] != backbone:
        raise RecipeError([f"backbone: {extra['backbone']!r} conflicts with --backbone {backbone}"], "command line")
    errors: list[str] = []
    cfg = validate_schema(merge(copy.deepcopy(raw or {}), extra), _schema(backbone), errors)
    data = cfg["data"]
    for key in ("height", "width"):
        if isinstance(data[key], int) and data[key] % 14:
            errors.append(f"data.{key}: {data[key]} is not a multiple of the patch size 14")
    if isinstance(data["min_views"], int) and isinstance(data["max_views"], int) and data["min_views"] > data["max_views"]:
        errors.append(f"data.min_views: {data['min_views']} is above data.max_views {data['max_views']}")
    if isinstance(data["pan_min"], float) and isinstance(data["pan_max"], float) and data["pan_min"] > data["pan_max"]:
        errors.append(f"data.pan_min: {data['pan_min']} is above data.pan_max {data['pan_max']}")
    phase = cfg["camera_phase"]
    if (isinstance(phase["steps"], int) and phase["steps"] > 0 and isinstance(data["min_views"], int)
            and isinstance(phase["max_views"], int) and data["min_views"] > phase["max_views"]):
        errors.append(f"camera_phase.max_views: {phase['max_views']} is below data.min_views {data['min_views']}")
    if isinstance(phase["steps"], int) and phase["steps"] > 0 and cfg["train"]["camera_lr"] == 0:
        errors.append("train.camera_lr: 0 would freeze the camera head in the camera phase as well; give a rate above "
                      "0, or camera_phase.steps=0")
    model = cfg["model"]
    if isinstance(model["embed_dim"], int) and isinstance(model["num_heads"], int) and model["embed_dim"] % model["num_heads"]:
        errors.append(f"model.num_heads: embed_dim {model['embed_dim']} is not divisible by {model['num_heads']} heads")
    if model.get("encoder_depth") and model["patch_embed"] == "conv":
        errors.append(f"model.encoder_depth: {model['encoder_depth']} blocks go over a convolutional stem; give "
                      "model.patch_embed=conv_stem or conv_stem_pos (got 'conv')")
    if model.get("dense_skip") and (model["dense_refine"] == 0 or model["patch_embed"] == "conv"):
        errors.append("model.dense_skip: needs model.dense_refine > 0 and a convolutional model.patch_embed "
                      f"(got {model['dense_refine']} and {model['patch_embed']!r})")
    if errors:
        raise RecipeError(errors, source)
    return cfg


def saved_teacher_config(raw: dict[str, Any], backbone: str | None = None,
                         source: str = "saved teacher configuration") -> dict[str, Any]:
    """A configuration primeify saved (a run's ``teacher.yaml``, a card's ``config``), validated again.

    A key the saved configuration predates (`_PREDATED`) takes the value that run trained with, not today's default,
    so that ``--resume`` continues the run it was started as and an older card builds the model it was trained as."""
    if not isinstance(raw, dict):
        raise RecipeError(["expected a mapping"], source)
    raw = merge(_PREDATED, raw)  # teacher_config copies raw before it changes anything
    found = raw.get("backbone")
    if backbone is not None and found not in (None, backbone):
        raise RecipeError([f"backbone: {found!r} conflicts with --backbone {backbone}"], source)
    return teacher_config(cast(str, backbone or found), (), raw, source)  # teacher_config refuses a non-name


def load_teacher_config(path: str | Path, backbone: str | None = None) -> dict[str, Any]:
    """A configuration saved by `dump_teacher_config` (a run's ``teacher.yaml``): `saved_teacher_config` of the file."""
    return saved_teacher_config(yaml.safe_load(Path(path).read_text()) or {}, backbone, str(path))


def dump_teacher_config(cfg: dict[str, Any], path: str | Path) -> None:
    Path(path).write_text(yaml.safe_dump(cfg, sort_keys=False))


def scene_options(data: dict[str, Any]) -> dict[str, Any]:
    """`SyntheticScenes` keyword arguments of a configuration's ``data`` section beyond the sizes and seed (a card
    written before the cameras' aim could turn has no pan: its teacher saw aims fixed at the centre)."""
    return {"pan": (data.get("pan_min", 0.0), data.get("pan_max", 0.0)), "shuffle": data.get("shuffle_views", False)}


def build_model(cfg: dict[str, Any], seed: int | None = None) -> nn.Module:
    """The twin of ``cfg["backbone"]`` at ``cfg["model"]``'s size, in eval mode (initialised from ``seed``)."""
    import torch

    if seed is not None:
        torch.manual_seed(seed)
    m, data = cfg["model"], cfg["data"]
    if cfg["backbone"] == "vggt":
        from ..twins.vggt import VGGT

        vggt = VGGT(img_size=max(data["height"], data["width"]), embed_dim=m["embed_dim"], depth=m["depth"],
                    num_heads=m["num_heads"], patch_embed=m["patch_embed"], camera_heads=m["num_heads"],
                    camera_trunk_depth=m["camera_trunk_depth"], camera_fl_act=m["camera_fl_act"],
                    dense_refine=m["dense_refine"], camera_patch_mean=m["camera_patch_mean"],
                    stem_convs=m["stem_convs"], encoder_depth=m["encoder_depth"])
        for module in (vggt.aggregator, vggt.aggregator.patch_embed):  # small enough to keep every activation
            if hasattr(module, "checkpointing"):
                setattr(module, "checkpointing", False)
        model: nn.Module = vggt
    else:
        from ..twins.pi3 import Pi3

        model = Pi3(embed_dim=m["embed_dim"], num_heads=m["num_heads"], dec_depth=2 * m["depth"],
                    enc_depth=m["encoder_depth"], head_depth=1, head_dim=m["head_dim"], head_heads=m["head_heads"],
                    patch_embed=m["patch_embed"], stem_convs=m["stem_convs"], dense_refine=m["dense_refine"],
                    dense_skip=m["dense_skip"])
    return model.eval()
