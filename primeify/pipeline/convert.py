"""`primeify convert`: a trained backbone in, its Prime version (an artifact) out.

teacher (adapter) -> wrap -> stage 1 + stage 2 distillation -> thresholds (fixed or calibrated on
held-out samples) -> artifact + summary. With no weights and no data it runs the embedded
demonstration: the backbone's shipped trained teacher (or, for a backbone without one, its tiny
random-weight configuration) on synthetic scenes at the teacher's resolution.
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import torch
from accelerate import PartialState
from torch import Tensor, nn
from torch.utils.data import Subset

from ..adapters import Adapter, SurgeryAdapter, get_adapter, list_backbones
from ..data.folders import ImageSequences
from ..data.synthetic import SyntheticScenes
from ..distill.trainer import Distiller
from ..errors import InputError, InputNotFoundError
from ..evaluate.calibrate import apply_point, calibrate_probe_budget, calibrate_thresholds, choose, explore
from ..evaluate.compare import add_counts, heads_per_mode, output_errors, run_under
from ..layers import gate
from ..layers.gate import AutoGate
from ..model import export
from ..model.surgery import apply_probe_budget, apply_thresholds, prime_layers, set_policy, share_gate, wrap
from ..seeds import derive_seed
from ..teachers.card import read_card, shipped_teacher_dir
from ..teachers.source import resolve_teacher
from .recipe import RecipeError, dump_recipe, load_recipe, merge, parse_overrides, validate_recipe
from .runs import RUN_RECORD, RunFolder, refuse_changes

if TYPE_CHECKING:
    from ..data import SizedDataset

__all__ = ["convert", "format_summary", "build_datasets", "size_problem", "held_out_split", "held_out_report"]

RUN_FILES = ("recipe.yaml", RUN_RECORD, "summary.json", export.CONFIG_NAME, export.WEIGHTS_NAME, gate.CACHE_NAME, "train")
RESULTS = ("summary.json", export.CONFIG_NAME, export.WEIGHTS_NAME)  # only a completed run has them


def build_datasets(adapter: Adapter, data: dict[str, Any], seed: int,
                   log: Callable[[str], None] = print) -> tuple[SizedDataset, SizedDataset | None, list[str]]:
    """(train, held-out, skipped files) from the recipe's ``data`` section; held-out scenes are never trained on."""
    if data["source"] == "synthetic":
        p = adapter.patch_size  # render straight at a size the backbone takes: multiples of its patch
        height, width = max(p, round(data["height"] / p) * p), max(p, round(data["width"] / p) * p)
        train = SyntheticScenes(data["num_scenes"], data["views"], height, width, seed=seed)
        held = derive_seed("held-out-scenes", seed=seed)  # never another run's training seed, as seed + 1 would be
        val = SyntheticScenes(data["val_samples"], data["views"], height, width, seed=held) if data["val_samples"] else None
        return train, val, []
    full = ImageSequences(data["path"], data["views"], sampling=data["sampling"], stride=data["stride"], seed=seed,
                          preprocess=adapter.preprocess, check_size=functools.partial(size_problem, adapter))
    train_idx, val_idx = held_out_split(full.samples, data["val_samples"], log)
    return Subset(full, train_idx), Subset(full, val_idx) if val_idx else None, [str(p) for p in full.skipped]


def size_problem(adapter: Adapter, height: int, width: int) -> str | None:
    """Why ``adapter``'s preprocessing cannot take a ``height`` x ``width`` image, or None if it can."""
    p = adapter.patch_size
    try:
        h, w = adapter.target_size(height, width)
    except (ValueError, ZeroDivisionError) as exc:
        return f"{width}x{height} pixels: {adapter.name}'s preprocessing refuses it ({exc})"
    if min(h, w) < p:
        return (f"{width}x{height} pixels would become {w}x{h} for {adapter.name}, less than one {p}-pixel patch "
                "across; crop or pad it to a less extreme aspect ratio")
    return None


def held_out_split(samples: Sequence[tuple[int, Sequence[int]]], count: int,
                   log: Callable[[str], None] = print) -> tuple[list[int], list[int]]:
    """(train, held-out) sample indices with no scene in both: whole scenes are held out, from the last
    one on, until ``count`` samples are reached (at most ``count`` are used); one scene always trains.

    ``samples`` are (scene index, frame indices) pairs. With a single scene no split is scene-disjoint:
    the held-out samples are then its last ``count`` samples and the training samples share no frame with
    them, and a note says so.
    """
    if count <= 0:
        return list(range(len(samples))), []
    scenes = sorted({scene for scene, _ in samples})
    if len(scenes) > 1:
        held: set[int] = set()
        for scene in reversed(scenes[1:]):
            if sum(1 for s, _ in samples if s in held) >= count:
                break
            held.add(scene)
        val = [i for i, (s, _) in enumerate(samples) if s in held][:count]
        return [i for i, (s, _) in enumerate(samples) if s not in held], val
    val = list(range(max(1, len(samples) - count), len(samples)))
    frames = {f for i in val for f in samples[i][1]}
    log(f"note: the data is one scene, so the {len(val)} held-out samples come from it too (frame-disjoint from "
        "training, not scene-disjoint); give several scene folders for held-out figures on unseen scenes")
    return [i for i in range(len(samples)) if i not in val and not frames & set(samples[i][1])], val


def _batches(dataset: SizedDataset, batch_size: int) -> Iterator[Tensor]:
    for start in range(0, len(dataset), batch_size):
        yield torch.stack([dataset[i]["images"] for i in range(start, min(len(dataset), start + batch_size))])


@torch.no_grad()
def held_out_report(model: nn.Module, forward: Callable, dataset: SizedDataset, batch_size: int) -> dict[str, Any]:
    """Routing mix per layer and output fidelity (routed vs exact) on held-out samples."""
    device = next(model.parameters()).device
    totals: dict[str, dict[str, int]] = {}
    errors: list[float] = []
    for images in _batches(dataset, batch_size):
        images = images.to(device)
        teacher, prime = run_under(forward, model, images, "exact"), run_under(forward, model, images, "routed")
        add_counts(totals, prime.modes)
        errors += output_errors(prime.outputs, teacher.outputs).values()
    heads = heads_per_mode(totals)
    n = max(1, sum(heads.values()))
    return {"layers": totals, "mix": {mode: count / n for mode, count in heads.items()},
            "relative_output_error": sum(errors) / len(errors) if errors else 0.0}


def _recipe(folder: RunFolder, mode: str, backbone: str, recipe: str | Path | None, extra: Sequence[str],
            demo: bool) -> dict[str, Any]:
    """The recipe the run uses: resolved anew, or, on --resume, the saved one with only allowed changes."""
    name = recipe or ("demo" if demo else backbone)
    if mode != "resume":
        return load_recipe(name, extra, backbone=backbone, backbones=list_backbones())
    saved = load_recipe(folder.config_path, backbones=list_backbones())
    if saved["backbone"] != backbone:
        raise RecipeError([f"backbone: the run in {folder.out} distils {saved['backbone']!r}, not {backbone!r}; "
                           f"resume it with --backbone {saved['backbone']}"], "command line")
    wanted = (load_recipe(recipe, extra, backbone=backbone, backbones=list_backbones()) if recipe else
              validate_recipe(merge(saved, parse_overrides(extra)), "command line", list_backbones()))
    refuse_changes(saved, wanted, str(recipe or "command line"))
    return wanted


def _teacher_size(backbone: str) -> list[str]:
    """The demonstration renders its scenes at the shipped teacher's own resolution (the recipe's without one)."""
    folder = shipped_teacher_dir(backbone)
    if folder is None:
        return []
    data = read_card(folder)["config"]["data"]
    return [f"data.height={data['height']}", f"data.width={data['width']}"]


def _teacher(folder: RunFolder, saved: dict[str, Any] | None, adapter: SurgeryAdapter, weights: str | Path | None,
             seed: int) -> tuple[nn.Module, dict[str, Any]]:
    """The model to distil; on --resume (``saved``: the run's teacher record) the one the run started from
    (another --weights is refused)."""
    if saved is not None and weights is not None and str(weights) != saved.get("weights"):
        raise RecipeError([f"--weights: the run in {folder.out} distils {saved['description']}, not {weights}; "
                           "resume without --weights"], "command line")
    model, record = resolve_teacher(adapter, weights, seed=seed, record=saved)
    if saved is not None and record.get("sha256") != saved.get("sha256"):
        raise RecipeError([f"--weights: the trained teacher {record['description']} is not the one the run in "
                           f"{folder.out} started from (its checksum changed); start a new run"], "command line")
    return model, record


def convert(backbone: str, out: str | Path, *, weights: str | Path | None = None, data: str | Path | None = None,
            recipe: str | Path | None = None, overrides: Sequence[str] = (), resume: bool = False,
            overwrite: bool = False, preset: str | None = None, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Distil ``backbone`` into a Prime artifact in ``out``; returns the summary (also in summary.json).

    Every input is checked before ``out`` changes; see `primeify.pipeline.runs` for what --resume and --overwrite keep.
    ``preset``: the Depth Anything 3 preset of a ``weights`` file that does not name its own.
    """
    began = time.perf_counter()
    adapter = get_adapter(backbone, preset=preset)
    folder = RunFolder(out, RUN_FILES, RESULTS, f"primeify convert --backbone {backbone}")
    mode = folder.check(resume, overwrite)  # on every process, before any of them writes
    record = folder.read_record() if mode == "resume" else {}  # what a resumed run was started from
    demo = record.get("demo", False) if mode == "resume" else weights is None and data is None
    if data is not None and not Path(data).is_dir():
        raise InputNotFoundError(f"--data {data}: no such folder (expected images, or folders of images per scene)")
    extra = list(overrides) + (["data.source=folder", f"data.path={data}"] if data is not None else [])
    if demo and mode != "resume":
        extra = [*_teacher_size(backbone), *extra]  # the command line's own sizes still win
    cfg = _recipe(folder, mode, backbone, recipe, extra, demo)
    seed = cfg["distill"]["seed"]
    model, teacher = _teacher(folder, record.get("teacher"), adapter, weights, seed)
    adapter = cast("Adapter", adapter)  # resolve_teacher has refused a surgery-only backbone
    if demo:
        log(f"DEMONSTRATION: {teacher['description']}, on synthetic scenes (pass --weights and --data for a real run)")
    else:
        log(f"teacher: {teacher['description']}")
    train, val, skipped = build_datasets(adapter, cfg["data"], seed, log)
    export_cfg = cfg["export"]
    if val is None and (export_cfg["thresholds"] == "calibrate" or export_cfg["max_auc_drop"] is not None
                        or export_cfg["max_abs_rel"] is not None):
        raise InputError("export.thresholds=calibrate (and any export.max_* floor) needs held-out samples: set "
                         "data.val_samples > 0, or export.thresholds=fixed")
    processes = PartialState(cpu=not torch.cuda.is_available())  # cpu=True: torchrun on CPUs means gloo
    if processes.is_main_process:  # only after every input has been checked
        folder.prepare(mode, log)
        if mode != "resume":
            dump_recipe(cfg, folder.config_path)
            (folder.out / RUN_RECORD).write_text(json.dumps({"backbone": backbone, "demo": demo, "teacher": teacher},
                                                            indent=2) + "\n")
    processes.wait_for_everyone()
    summary = {"backbone": backbone, "demo": demo, "teacher": teacher, "train_samples": len(train),
               "held_out_samples": len(val) if val is not None else 0, "skipped_images": skipped}
    try:
        _distil(adapter, model, cfg, train, val, folder, summary, resume=mode == "resume", began=began, log=log)
    except BaseException:
        if processes.is_main_process:
            folder.failed(log)
        raise
    if processes.is_main_process:
        (folder.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        folder.finished()
    return summary


def _distil(adapter: Adapter, model: nn.Module, cfg: dict[str, Any], train: SizedDataset, val: SizedDataset | None,
            folder: RunFolder, summary: dict[str, Any], *, resume: bool, began: float,
            log: Callable[[str], None]) -> None:
    """Wrap, train both stages, then (on the main process) choose the thresholds and export; results go into
    ``summary``, which the artifact embeds."""
    seed, export_cfg = cfg["distill"]["seed"], cfg["export"]
    wrap(model, cfg["backbone"], config={**cfg["surgery"], "seed": seed, "tau_low": export_cfg["tau_low"],
                                         "tau_high": export_cfg["tau_high"], "probe_budget": export_cfg["probe_budget"],
                                         "tuned_projections": cfg["distill"]["stage2"]["train_exact_projections"]})
    # min_tokens "auto", measured where the conversion runs (at the mix the thresholds aim for), kept in the artifact
    exact = export_cfg["exact_fraction"]
    if cfg["surgery"]["criterion"] == "probe":  # (mean, surrogate, exact, strided): the probe's modes share the rest
        modes = cfg["surgery"]["probe_modes"].split("+")
        share = (1.0 - exact) / len(modes)
        mix: tuple[float, ...] = (*(share if m in modes else 0.0 for m in ("mean", "surrogate")), exact,
                                  share if "strided" in modes else 0.0)
    else:
        mix = (export_cfg["mean_fraction"], max(0.0, 1.0 - export_cfg["mean_fraction"] - exact), min(1.0, exact))
    share_gate(model, AutoGate(folder.out / gate.CACHE_NAME, mix, log=log))

    # convert() has refused calibrated thresholds and fidelity floors without held-out samples (val).
    def before_stage(stage: str) -> None:  # stage 2 trains its soft gates at the thresholds that will be exported
        if stage == "stage2" and export_cfg["thresholds"] == "calibrate":
            tau = calibrate_thresholds(model, adapter.forward, _batches(cast("SizedDataset", val), cfg["data"]["batch_size"]),
                                       export_cfg["exact_fraction"], export_cfg["mean_fraction"])
            apply_thresholds(model, *tau)

    distiller = Distiller(model, adapter.forward, train, cfg["distill"], folder.out / "train",
                          batch_size=cfg["data"]["batch_size"], workers=cfg["data"]["workers"])
    # A resumed run that never reached a checkpoint starts from step 0, with its saved recipe.
    stages = distiller.fit(resume="latest" if resume and folder.checkpoint() else None, before_stage=before_stage)
    summary["stages"] = [vars(s) for s in stages]
    if not distiller.accelerator.is_main_process:
        return
    if export_cfg["thresholds"] == "calibrate":  # the probe's budget at the same exact share, whichever criterion
        budget = calibrate_probe_budget(model, adapter.forward, _batches(cast("SizedDataset", val), cfg["data"]["batch_size"]),
                                        export_cfg["exact_fraction"])
        apply_probe_budget(model, budget)
    floors = {k: export_cfg[f"max_{k}"] for k in ("auc_drop", "abs_rel") if export_cfg[f"max_{k}"] is not None}
    if floors:  # the fidelity floor needs the trained surrogates: chosen after stage 2, on the held-out samples
        held = cast("SizedDataset", val)
        rows = explore(adapter, model, [held[i]["images"] for i in range(len(held))], export_cfg["mean_fraction"])
        chosen, reachable = choose(rows, floors)
        apply_point(model, chosen)
        summary["calibration"] = {"targets": floors, "reachable": reachable, "chosen": chosen, "explored": rows}
        if not reachable:
            log(f"WARNING: no explored point meets {floors}; exported the closest (exact share "
                f"{chosen['mix']['exact']:.3f}); see summary.json")
    first = next(iter(prime_layers(model).values()))  # one global pair and budget: fixed, or calibrated
    summary["thresholds"] = {"mode": export_cfg["thresholds"], "tau_low": first.tau_low, "tau_high": first.tau_high}
    summary["probe_budget"] = {"mode": export_cfg["thresholds"], "budget": first.probe_budget}
    summary["criterion"] = first.config.criterion
    if val is not None:
        summary["held_out"] = held_out_report(model, adapter.forward, val, cfg["data"]["batch_size"])
    summary["seconds"] = time.perf_counter() - began
    set_policy(model, "routed")
    export.save(model, folder.out, summary=summary)


def format_summary(summary: dict[str, Any]) -> str:
    lines = [f"primeify convert: {summary['backbone']}{' (demonstration)' if summary['demo'] else ''}",
             f"  teacher: {summary['teacher']['description']}"]
    for stage in summary["stages"]:
        losses = ", ".join(f"{k} {v:.4f}" for k, v in stage["losses"].items())
        lines.append(f"  {stage['name']}: {stage['steps']} steps, final losses {losses}")
    t, b = summary["thresholds"], summary["probe_budget"]
    lines.append(f"  criterion {summary['criterion']}: probe budget ({b['mode']}) {b['budget']:.4g}; router thresholds "
                 f"({t['mode']}): tau_low {t['tau_low']:.4g}, tau_high {t['tau_high']:.4g}")
    if "held_out" in summary:
        held = summary["held_out"]
        mix = ", ".join(f"{k} {100 * v:.1f} %" for k, v in held["mix"].items() if v > 0)
        lines.append(f"  routing on {summary['held_out_samples']} held-out samples: {mix}; "
                     f"relative output error {held['relative_output_error']:.4f}")
    if summary["skipped_images"]:
        lines.append(f"  skipped {len(summary['skipped_images'])} unreadable or unusable images (see the warnings and "
                     "summary.json)")
    lines.append(f"  {summary['train_samples']} training samples, {summary['seconds']:.1f} s")
    return "\n".join(lines)
