"""`primeify teacher train`: configuration in, a trained teacher folder (weights + card) out.

The run folder holds ``teacher.yaml`` (the resolved configuration), ``train/`` (checkpoints and
``log.jsonl``) and, once training is done, ``model.safetensors`` and ``card.json``; `primeify.pipeline.runs`
says what ``--resume`` and ``--overwrite`` keep (the saved configuration; the old run until the new
one completes).
"""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, cast

import torch

from ..pipeline.runs import RunFolder, flatten, refuse_changes
from .card import CARD_NAME, WEIGHTS_NAME, load_teacher, save_teacher
from .config import build_model, dump_teacher_config, load_teacher_config, teacher_config
from .transfer import init_record, initial_weights

__all__ = ["train_teacher", "describe_run", "describe_machine", "finish_teacher", "format_card", "EVAL_VIEWS"]

CONFIG_NAME = "teacher.yaml"
RUN_FILES = (CONFIG_NAME, "train", WEIGHTS_NAME, CARD_NAME)
EVAL_VIEWS = (4, 8, 16)


def _resolve(backbone: str, folder: RunFolder, mode: str, overrides: Sequence[str]) -> dict[str, Any]:
    if mode != "resume":
        return teacher_config(backbone, overrides)
    saved = load_teacher_config(folder.config_path, backbone)
    wanted = teacher_config(backbone, overrides, raw=saved)  # overrides validated and coerced
    refuse_changes(saved, wanted)
    return wanted


def describe_run(cfg: dict[str, Any]) -> str:
    """The command that reproduces a run of ``cfg``: its differences from the defaults as overrides."""
    default = flatten(teacher_config(cfg["backbone"]))
    overrides = [f"{k}={v}" for k, v in flatten(cfg).items() if default.get(k) != v]
    return " ".join(["primeify teacher train --backbone", cfg["backbone"], "--out DIR", *overrides])


def describe_machine(device: str | torch.device = "cpu") -> dict[str, Any]:
    """What a wall time was measured on: the processor (or GPU), its native bfloat16, torch's CPU threads.

    The same command can take twice as long on another 2-core machine; a card's ``seconds`` means little without it.
    """
    from ..bench.dtype import cpu_bf16_support

    try:
        cpuinfo = Path("/proc/cpuinfo").read_text()
    except OSError:  # not Linux
        cpuinfo = ""
    # Linux names the model in /proc/cpuinfo; platform.processor() often says only "x86_64"
    names = [line.split(":", 1)[1].strip() for line in cpuinfo.splitlines() if line.startswith("model name")]
    cpu = names[0] if names else platform.processor() or platform.machine()
    machine: dict[str, Any] = {"cpu": cpu, "cpu_bf16": cpu_bf16_support(cpuinfo), "threads": torch.get_num_threads()}
    if torch.device(device).type == "cuda":
        machine["gpu"] = torch.cuda.get_device_name(device)
    return machine


def train_teacher(backbone: str, out: str | Path, *, overrides: Sequence[str] = (), resume: bool = False,
                  overwrite: bool = False, log: Callable[[str], None] = print) -> dict[str, Any] | None:
    """Train ``backbone``'s teacher into ``out``; returns its card (None on processes other than the main one)."""
    from accelerate import PartialState

    folder = RunFolder(out, RUN_FILES, (WEIGHTS_NAME, CARD_NAME), f"primeify teacher train --backbone {backbone}")
    mode = folder.check(resume, overwrite)
    cfg = _resolve(backbone, folder, mode, overrides)
    fresh = not (mode == "resume" and folder.checkpoint() is not None)
    model = build_model(cfg, seed=cfg["train"]["seed"])
    record = None
    if cfg["train"]["init"]:  # checked before the folder changes, on a resume too: the card names the start
        target = model.state_dict()
        start = initial_weights(cfg, target)
        record = init_record(cfg["train"]["init"], start, target)
        if fresh:  # a resume's checkpoint holds the weights; a Pi3 trunk leaves VGGT's heads at the seed's
            model.load_state_dict(start, strict=record["backbone"] == cfg["backbone"])
    processes = PartialState(cpu=not torch.cuda.is_available())
    if processes.is_main_process:  # every check has passed
        folder.prepare(mode, log)
        dump_teacher_config(cfg, folder.config_path)
    processes.wait_for_everyone()

    from .trainer import TeacherTrainer

    trainer = TeacherTrainer(model, cfg, folder.out / "train")
    try:
        summary = trainer.fit(resume=not fresh)
        if not trainer.accelerator.is_main_process:
            return None
        # the machine of the run's last segment (a resumed run may have begun on another one)
        training = {"command": describe_run(cfg), "seed": cfg["train"]["seed"], **summary,
                    "machine": describe_machine(trainer.accelerator.device)}
        if record is not None:
            training["init"] = record
        card = finish_teacher(model, cfg, folder.out, training, log=log)
    except BaseException:
        if processes.is_main_process:
            folder.failed(log)
        raise
    folder.finished()
    return card


def finish_teacher(model: torch.nn.Module, cfg: dict[str, Any], out: Path, training: dict[str, Any],
                   log: Callable[[str], None] = print, views: Sequence[int] = EVAL_VIEWS) -> dict[str, Any]:
    """Store the weights, measure the stored teacher on the held-out scenes, and write its card."""
    from primeify.adapters import Adapter, get_adapter

    from ..analyze.attention import attention_structure
    from ..data.synthetic import SyntheticScenes
    from .evaluate import evaluate_teacher

    began = time.perf_counter()
    save_teacher(model, cfg, out, {"training": training})
    stored, card = load_teacher(out)  # everything below is measured on the float16 weights as shipped
    adapter = cast(Adapter, get_adapter(cfg["backbone"]))  # a teacher's backbone (vggt, pi3) is built in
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
        where = t.get("machine")
        on = f" ({where.get('gpu') or where['cpu']}, {where['threads']} threads)" if where else ""
        lines.append(f"trained: {t.get('command')} ({t.get('steps')} steps, {t.get('seconds', 0) / 60:.1f} min on "
                     f"{t.get('processes', 1)} process(es){on}, final losses "
                     + ", ".join(f"{k} {v:.3f}" for k, v in t.get("final_losses", {}).items()) + ")")
    if "accuracy" in card:
        lines += ["", format_teacher_table(card["accuracy"])]
    if "attention" in card:
        lines += ["", f"on {card['attention']['scenes']} held-out scenes of {card['attention']['views']} views:",
                  format_attention_structure(card["attention"])]
    return "\n".join(lines)
