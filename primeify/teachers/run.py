"""`primeify teacher train`: configuration in, a trained teacher folder (weights + card) out.

The run folder holds ``teacher.yaml`` (the resolved configuration), ``train/`` (checkpoints and
``log.jsonl``) and, once training is done, ``model.safetensors`` and ``card.json``. ``--resume``
continues from the newest complete checkpoint with the *saved* configuration; an override that
changes it is refused, naming the key. Every check runs before the folder is touched.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from ..recipe import RecipeError
from .card import CARD_NAME, WEIGHTS_NAME, load_teacher, save_teacher
from .config import build_model, dump_teacher_config, load_teacher_config, teacher_config

__all__ = ["train_teacher", "describe_run", "finish_teacher", "format_card", "EVAL_VIEWS"]

CONFIG_NAME = "teacher.yaml"
RUN_FILES = (CONFIG_NAME, "train", WEIGHTS_NAME, CARD_NAME)
EVAL_VIEWS = (4, 8, 16)


def _flat(tree: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in tree.items():
        out.update(_flat(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value})
    return out


def _resolve(backbone: str, out: Path, overrides: Sequence[str], resume: bool, overwrite: bool) -> dict[str, Any]:
    existing = [name for name in RUN_FILES if (out / name).exists()]
    if resume:
        if not (out / CONFIG_NAME).is_file():
            raise FileNotFoundError(f"--resume: {out} holds no teacher run ({CONFIG_NAME} is missing); "
                                    "start one without --resume")
        saved = load_teacher_config(out / CONFIG_NAME, backbone)
        have, wanted = _flat(saved), _flat(teacher_config(backbone, overrides, raw=saved))  # overrides validated, coerced
        changed = [f"{k} (run: {have[k]!r}, given: {v!r})" for k, v in wanted.items() if have[k] != v]
        if changed:
            raise RecipeError([f"{c}: a resumed run keeps its saved configuration; start a new run to change it"
                               for c in changed], "command line")
        return saved
    if existing and not overwrite:
        raise FileExistsError(f"{out} already holds a teacher run ({', '.join(existing)}); pass --resume to continue "
                              "it, --overwrite to replace it, or choose another --out")
    return teacher_config(backbone, overrides)


def describe_run(cfg: dict[str, Any]) -> str:
    """The command that reproduces a run of ``cfg``: its differences from the defaults as overrides."""
    default = _flat(teacher_config(cfg["backbone"]))
    overrides = [f"{k}={v}" for k, v in _flat(cfg).items() if default.get(k) != v]
    return " ".join(["primeify teacher train --backbone", cfg["backbone"], "--out DIR", *overrides])


def train_teacher(backbone: str, out: str | Path, *, overrides: Sequence[str] = (), resume: bool = False,
                  overwrite: bool = False, log: Callable[[str], None] = print) -> dict[str, Any] | None:
    """Train ``backbone``'s teacher into ``out``; returns its card (None on processes other than the main one)."""
    from accelerate import PartialState

    out = Path(out)
    cfg = _resolve(backbone, out, overrides, resume, overwrite)
    processes = PartialState(cpu=not torch.cuda.is_available())
    if processes.is_main_process:  # every check has passed
        if overwrite and not resume:
            for name in RUN_FILES:
                path = out / name
                if path.is_dir():
                    shutil.rmtree(path)
                elif path.exists():
                    path.unlink()
        out.mkdir(parents=True, exist_ok=True)
        dump_teacher_config(cfg, out / CONFIG_NAME)
    processes.wait_for_everyone()

    from .trainer import TeacherTrainer

    model = build_model(cfg, seed=cfg["train"]["seed"])
    trainer = TeacherTrainer(model, cfg, out / "train")
    summary = trainer.fit(resume=resume)
    if not trainer.accelerator.is_main_process:
        return None
    training = {"command": describe_run(cfg), "seed": cfg["train"]["seed"], **summary}
    return finish_teacher(model, cfg, out, training, log=log)


def finish_teacher(model: torch.nn.Module, cfg: dict[str, Any], out: Path, training: dict[str, Any],
                   log: Callable[[str], None] = print, views: Sequence[int] = EVAL_VIEWS) -> dict[str, Any]:
    """Store the weights, measure the stored teacher on the held-out scenes, and write its card."""
    from primeify.adapters import get_adapter

    from ..analyze.attention import attention_structure
    from ..data.synthetic import SyntheticScenes
    from .evaluate import evaluate_teacher

    began = time.perf_counter()
    save_teacher(model, cfg, out, {"training": training})
    stored, card = load_teacher(out)  # everything below is measured on the float16 weights as shipped
    adapter = get_adapter(cfg["backbone"])
    data = cfg["data"]
    log(f"evaluating {cfg['name']} on {data['held_out_scenes']} held-out scenes at {', '.join(map(str, views))} views")
    card["accuracy"] = evaluate_teacher(adapter, stored, data, views)
    scenes = SyntheticScenes(4, max(views), data["height"], data["width"], seed=data["held_out_seed"])
    card["attention"] = {"views": max(views), "scenes": 4,
                         **attention_structure(adapter, stored, (scenes[i]["images"][None] for i in range(4)))}
    card["evaluation_seconds"] = time.perf_counter() - began
    (out / CARD_NAME).write_text(json.dumps(card, indent=2) + "\n")
    return card


def format_card(card: dict[str, Any]) -> str:
    """A teacher card for people: what it is, how it was trained, its held-out table, its attention."""
    from ..analyze.attention import format_attention_structure
    from .evaluate import format_teacher_table

    m, t = card["config"]["model"], card.get("training", {})
    lines = [f"teacher {card['name']} ({card['backbone']} architecture): "
             + ", ".join(f"{k} {v}" for k, v in m.items()) + f"; {card['weights']['parameters'] / 1e6:.2f} M parameters, "
             f"{card['weights']['dtype']} weights, sha256 {card['weights']['sha256'][:12]}..."]
    if t:
        lines.append(f"trained: {t.get('command')} ({t.get('steps')} steps, {t.get('seconds', 0) / 60:.1f} min on "
                     f"{t.get('processes', 1)} process(es), final losses "
                     + ", ".join(f"{k} {v:.3f}" for k, v in t.get("final_losses", {}).items()) + ")")
    if "accuracy" in card:
        lines += ["", format_teacher_table(card["accuracy"])]
    if "attention" in card:
        lines += ["", f"on {card['attention']['scenes']} held-out scenes of {card['attention']['views']} views:",
                  format_attention_structure(card["attention"])]
    return "\n".join(lines)
