"""`TeacherTrainer`: train a teacher twin on synthetic scenes with exact ground truth, on `accelerate`.

Every step draws its view count S in [min_views, max_views] and its scenes from (seed, step) alone:
step t renders ``SyntheticScenes(seed)[t * batch + i]`` seen by S cameras, so the data never
repeats, any number of processes that divides the batch sees the same global batch, and a run
resumed from a checkpoint replays exactly what an uninterrupted one would have seen. AdamW with
linear warm-up and cosine decay. A ``camera_phase`` of P steps comes first: the camera loss alone
(Pi3: with its local points, see ``_NOT_CAMERA``) on at most ``camera_phase.max_views`` views, with
its own warm-up and cosine; at step P the optimizer starts afresh and every loss follows for
``train.steps`` steps (P + ``train.steps`` in all), the camera head's parameters at their own peak
with ``train.camera_lr``. With ``loss.match`` > 0, the first ``loss.match_heads`` heads of every
global layer are also trained towards the true correspondences (`primeify.teachers.matching`).
Checkpoints (weights, optimizer, scheduler, RNG) are the
distiller's atomic safetensors + JSON folders; ``log.jsonl`` gets one line per logged step, and with
``train.eval_every`` > 0 ``held_out.jsonl`` the held-out scores (`evaluate_teacher`) every that many steps.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import torch
from torch import Tensor, nn

from ..adapters import Adapter, get_adapter
from ..adapters.common import flatten_outputs
from ..data.synthetic import SyntheticScenes
from ..distill.checkpoint import (
    append_jsonl,
    checkpoint_all_processes,
    latest_checkpoint,
    load_checkpoint,
    set_rng_state,
    truncate_jsonl,
)
from ..distill.schedule import warmup_cosine_factor
from ..errors import InputError, InputNotFoundError
from .config import scene_options
from .losses import pi3_loss, vggt_loss
from .matching import AttentionTaps, patch_correspondences

__all__ = ["TeacherTrainer", "views_for_step", "training_batch", "total_steps"]

_LOSSES = {"vggt": vggt_loss, "pi3": pi3_loss}
# The loss weights that the camera phase sets to 0: every term but the camera's, and for Pi3 its local points', at
# whose least-squares scale its translations are compared (untrained points would give that scale at random).
_NOT_CAMERA = {"vggt": ("depth", "points", "match"), "pi3": ("conf", "match")}
# The camera head's modules, which ``train.camera_lr`` trains at their own peak after the camera phase.
_CAMERA_MODULES = {"vggt": ("camera_head",), "pi3": ("camera_decoder", "camera_head")}
_KEYS = ("images", "depth", "world_points", "valid", "intrinsics", "extrinsics")


def views_for_step(data: dict[str, Any], seed: int, step: int, max_views: int | None = None) -> int:
    """The view count of ``step``: uniform in [min_views, max_views], a function of (seed, step) only."""
    g = torch.Generator().manual_seed(seed * 1_000_003 + step)
    return int(torch.randint(data["min_views"], (max_views or data["max_views"]) + 1, (1,), generator=g))


def total_steps(cfg: dict[str, Any]) -> int:
    """Every step of a run: the camera phase's, then ``train.steps``."""
    return cfg["camera_phase"]["steps"] + cfg["train"]["steps"]


def training_batch(data: dict[str, Any], step: int, indices: range, max_views: int | None = None) -> dict[str, Tensor]:
    """Samples ``indices`` of the global batch of ``step``, stacked: images (b, S, 3, H, W) and ground truth
    (``max_views``: a lower cap than ``data``'s, as in the camera phase)."""
    views = views_for_step(data, data["seed"], step, max_views)
    scenes = SyntheticScenes(2**31 - 1, views, data["height"], data["width"], seed=data["seed"], **scene_options(data))
    samples = [scenes[step * data["batch_size"] + i] for i in indices]
    return {k: torch.stack([s[k] for s in samples]) for k in _KEYS}


class TeacherTrainer:
    """Train the model of a teacher configuration (`primeify.teachers.config`).

    Args:
        model: the twin built from ``cfg`` (`build_model`).
        cfg: the validated teacher configuration.
        out_dir: where ``checkpoint-<step>/`` and ``log.jsonl`` go.
        accelerator: an `accelerate.Accelerator`; one is made if None (gloo on CPUs under torchrun).
    """

    def __init__(self, model: nn.Module, cfg: dict[str, Any], out_dir: str | Path, *, accelerator: Any = None) -> None:
        from accelerate import Accelerator

        self.cfg, self.out_dir = cfg, Path(out_dir)
        gpu = torch.cuda.is_available()
        self.accelerator = accelerator or Accelerator(mixed_precision=cfg["train"]["mixed_precision"], cpu=not gpu)
        world, batch = self.accelerator.num_processes, cfg["data"]["batch_size"]
        if batch % world:
            raise InputError(f"data.batch_size {batch} is not divisible by the {world} processes")
        self.local = batch // world
        self.raw_model = model
        self.loss_fn = _LOSSES[cfg["backbone"]]
        self.adapter = cast(Adapter, get_adapter(cfg["backbone"]))  # a teacher's backbone (vggt, pi3) is built in
        self.log_file = self.out_dir / "log.jsonl"
        self.held_out_file = self.out_dir / "held_out.jsonl"

    def _taps(self) -> AttentionTaps | None:
        """Hooks on the global attention layers for the correspondence loss (None without one)."""
        if not self.cfg["loss"]["match"]:
            return None
        adapter, model = self.adapter, self.raw_model
        modules = [(model.get_submodule(path), adapter.spec(model, path, model.get_submodule(path)))
                   for path in adapter.targets(model)]
        return AttentionTaps(modules, self.cfg["loss"]["match_heads"], adapter.special_tokens)

    def _param_groups(self) -> list[dict[str, Any]]:
        """One group at ``train.lr``; with ``train.camera_lr`` the camera head's parameters in a second at that peak."""
        lr = self.cfg["train"]["camera_lr"]
        if lr is None:
            return [{"params": list(self.raw_model.parameters())}]
        prefixes = tuple(f"{m}." for m in _CAMERA_MODULES[self.cfg["backbone"]])
        named = list(self.raw_model.named_parameters())
        return [{"params": [p for n, p in named if not n.startswith(prefixes)]},
                {"params": [p for n, p in named if n.startswith(prefixes)], "lr": lr}]

    def _schedule(self, optimizer: torch.optim.Optimizer) -> torch.optim.lr_scheduler.LambdaLR:
        """Warm-up and cosine over the camera phase at its own peak, then again over ``train.steps`` at each group's
        peak (``train.lr``, or ``train.camera_lr`` for the camera head's)."""
        t, phase = self.cfg["train"], self.cfg["camera_phase"]
        first = warmup_cosine_factor(phase["warmup_steps"], phase["steps"])
        rest = warmup_cosine_factor(t["warmup_steps"], t["steps"])

        def factor_at(peak: float) -> Callable[[int], float]:
            ratio = phase["lr"] / peak if peak else 0.0  # LambdaLR scales the group's own lr, its peak

            def factor(step: int) -> float:
                return ratio * first(step) if step < phase["steps"] else rest(step - phase["steps"])

            return factor

        return torch.optim.lr_scheduler.LambdaLR(optimizer, [factor_at(g["lr"]) for g in optimizer.param_groups])

    def _score_held_out(self, step: int) -> None:
        """One line of ``held_out.jsonl``: the current weights on ``train.eval_scenes`` held-out scenes of
        ``train.eval_views`` views. The RNG is restored afterwards, so the run trains the weights it would without."""
        from .evaluate import evaluate_teacher

        t = self.cfg["train"]
        with torch.random.fork_rng(devices=[]):
            report = evaluate_teacher(self.adapter, self.raw_model, self.cfg["data"], (t["eval_views"],),
                                      t["eval_scenes"], device=str(self.accelerator.device))
        self.raw_model.train()
        append_jsonl(self.held_out_file, {"step": step, "views": t["eval_views"], "scenes": t["eval_scenes"],
                                          **report["views"][str(t["eval_views"])]["teacher"]})

    def fit(self, resume: bool = False, on_step: Callable[[int], None] | None = None) -> dict[str, Any]:
        """Train to `total_steps` (from the latest checkpoint when ``resume``); returns a summary."""
        from ..progress import Progress

        acc, t, phase = self.accelerator, self.cfg["train"], self.cfg["camera_phase"]
        params = list(self.raw_model.parameters())
        optimizer = torch.optim.AdamW(self._param_groups(), lr=t["lr"], weight_decay=t["weight_decay"])
        schedule = self._schedule(optimizer)
        camera_only = {**self.cfg["loss"], **dict.fromkeys(_NOT_CAMERA[self.cfg["backbone"]], 0.0)}
        steps = total_steps(self.cfg)
        start, history, seconds, skipped = 0, [], 0.0, 0
        if resume:
            path = latest_checkpoint(self.out_dir)
            if path is None:
                raise InputNotFoundError(f"--resume: no complete checkpoint in {self.out_dir}")
            loaded = load_checkpoint(path, acc.process_index)
            self.raw_model.load_state_dict(loaded["weights"])
            optimizer.load_state_dict(loaded["optimizer"])
            state = loaded["trainer_state"]
            schedule.load_state_dict(state["scheduler"])
            if loaded["rng"] is not None:
                set_rng_state(loaded["rng"])
            start, history, seconds, skipped = state["step"], state["history"], state["seconds"], state["skipped"]
            if acc.is_main_process:
                truncate_jsonl(self.log_file, "step", start)
                truncate_jsonl(self.held_out_file, "step", start)
        model = acc.prepare(self.raw_model)
        model.train()
        began = time.perf_counter() - seconds
        rank = acc.process_index
        bar = Progress(steps, start, f"teacher {self.cfg['name']}", disable=not acc.is_main_process)
        taps = self._taps()
        for step in range(start, steps):
            in_phase = step < phase["steps"]
            if step == phase["steps"] > 0:  # the full losses start from a fresh optimizer (a resume here too)
                optimizer.state.clear()
            weights = camera_only if in_phase else self.cfg["loss"]
            batch = training_batch(self.cfg["data"], step, range(rank * self.local, (rank + 1) * self.local),
                                   min(phase["max_views"], self.cfg["data"]["max_views"]) if in_phase else None)
            batch = {k: v.to(acc.device) for k, v in batch.items()}
            with acc.autocast():
                outputs = flatten_outputs(model(batch["images"]))
                terms = self.loss_fn(outputs, batch, weights)
                if taps is not None:
                    match = taps.loss(patch_correspondences(batch, self.adapter.patch_size))
                    total = terms.pop("total") + weights["match"] * match
                    terms = {**terms, "match": match, "total": total}
            acc.backward(terms["total"])
            bad = float(not all(p.grad is None or bool(torch.isfinite(p.grad).all()) for p in params))
            if acc.num_processes > 1:  # every process skips the same steps
                bad = float(acc.reduce(torch.tensor(bad, device=acc.device), "max"))
            finite = bad == 0
            if finite:
                if t["max_grad_norm"]:
                    acc.clip_grad_norm_(params, t["max_grad_norm"])
                optimizer.step()
            else:  # a rare degenerate batch (e.g. an ill-conditioned SVD in Pi3's camera head): no update
                skipped += 1
            schedule.step()
            optimizer.zero_grad(set_to_none=True)
            values = torch.stack([v.detach().float() for v in terms.values()])
            if acc.num_processes > 1:  # the loss of the whole batch, not of this process's part
                values = acc.reduce(values, "mean")
            record = dict(zip(terms, values.tolist()))
            history = [*history[-49:], record]
            bar.update(1)
            bar.set_postfix({k: f"{v:.3f}" for k, v in record.items()})
            if acc.is_main_process and (step + 1) % t["log_every"] == 0:
                append_jsonl(self.log_file, {"step": step + 1, "views": batch["images"].shape[1],
                                             "lr": schedule.get_last_lr()[0], "time": time.perf_counter() - began,
                                             **record})
            if t["eval_every"] and (step + 1) % t["eval_every"] == 0 and acc.is_main_process:
                self._score_held_out(step + 1)  # before the checkpoint: a resume from it never scores a step twice
            if (step + 1) % t["checkpoint_every"] == 0 or step + 1 == steps:
                state = {"step": step + 1, "history": history, "seconds": time.perf_counter() - began,
                         "skipped": skipped, "scheduler": schedule.state_dict()}
                checkpoint_all_processes(acc, self.out_dir, step + 1, weights=self.raw_model.state_dict(),
                                         optimizer=optimizer, trainer_state=state, keep=t["keep_checkpoints"])
            if on_step is not None:
                on_step(step + 1)
        bar.close()
        if taps is not None:
            taps.remove()
        self.raw_model.eval()
        losses = {k: sum(h[k] for h in history) / len(history) for k in history[-1]} if history else {}
        return {"steps": steps, "seconds": time.perf_counter() - began, "skipped_steps": skipped,
                "final_losses": losses, "processes": acc.num_processes}
