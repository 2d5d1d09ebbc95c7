"""`Distiller`: the paper's two-stage distillation on `accelerate`.

Stage 1 (layer-local): every wrapped layer runs under the ``distill`` policy. The exact output
flows on, so each layer sees the teacher's own hidden states, and every head's router and
surrogate are trained against that layer's exact attention (router and latent losses). One
forward pass of the model gives all layers' losses.

Stage 2 (joint): the layers run under the ``soft`` policy and the surrogates (and, when asked,
the exact branches' projections) are fine-tuned together, the routers frozen as in the paper
(``train_routers`` unfreezes them), so that the model's outputs match the teacher's: the same
model run under the ``exact`` policy on the same batch (``target: outputs``); or each wrapped layer's output
matches the teacher's output of that layer (``layers``); or both. The loss per tensor is the
mean squared error divided by the teacher tensor's variance, so that outputs of every scale
count alike. With ``train_exact_projections`` the routed path's own copies of the q/k/v and output
projections (`primeify.layers.tuned`) are tuned too; the base model is never changed, so the teacher pass is
the original model under the ``exact`` policy.

Mean pooling needs no training; export adds it by thresholds. Data order is a function of
(seed, stage, epoch) and each sample's surrogate dropout of (seed, stage, micro-batch, sample) (seeds from
`primeify.seeds.derive_seed`); ``workers`` loader processes only read the samples of that order ahead of the
step. So a run resumed from a checkpoint replays exactly the batches an uninterrupted run would have seen,
with any number of workers, and a batch split over any number of processes that divides it trains as on one
process (up to the float rounding of the gradient all-reduce).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import time
from collections.abc import Callable, Generator, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset

from ..errors import InputError, InputNotFoundError
from ..layers.attention import PrimeAttention
from ..layers.modes import BINARY, PAPER_STAGE2, THREE_MODES
from ..model.surgery import prime_layers, set_policy
from ..seeds import derive_seed
from .checkpoint import (
    append_jsonl,
    checkpoint_all_processes,
    latest_checkpoint,
    load_checkpoint,
    set_rng_state,
    truncate_jsonl,
)
from .schedule import warmup_cosine
from .stage1 import Stage1Policy

if TYPE_CHECKING:
    from ..data import SizedDataset

__all__ = ["Distiller", "StageSummary", "ResumePoint", "STAGES"]

STAGES = ("stage1", "stage2")


@dataclass
class StageSummary:
    name: str
    steps: int
    losses: dict[str, float] = field(default_factory=dict)  # mean of the stage's last 10 steps
    seconds: float = 0.0


@dataclass
class ResumePoint:
    """Where a checkpoint left the run: its ``trainer_state.json`` (the tensors are saved beside it)."""

    stage: str
    stage_step: int  # optimizer steps done in ``stage`` (0: at its start)
    global_step: int
    history: list[dict[str, float]]  # loss terms of the stage's last steps, for its summary
    seconds: float
    scheduler: dict[str, Any] | None
    done: list[dict[str, Any]]  # the finished stages' summaries
    thresholds: dict[str, list[float]]  # each layer's (tau_low, tau_high) at the checkpoint


@dataclass
class _StageRun:
    """What one stage trains with."""

    stage: str
    layers: dict[str, PrimeAttention]
    params: list[nn.Parameter]
    saved: dict[str, Tensor]  # what its checkpoints hold: every distilled weight
    total: int
    optimizer: torch.optim.Optimizer
    schedule: torch.optim.lr_scheduler.LambdaLR
    model: nn.Module  # prepared by accelerate


def _normalised_mse(student: Tensor, teacher: Tensor) -> Tensor:
    """Mean over samples of MSE / teacher variance: per sample, so that a batch split over
    processes averages to the same loss as the whole batch on one."""
    teacher, student = teacher.float().flatten(1), student.float().flatten(1)  # (B, everything else)
    return ((student - teacher).square().mean(dim=1) / teacher.var(dim=1, unbiased=False).clamp_min(1e-6)).mean()


class Distiller:
    """Train the routers and surrogates of a wrapped model.

    Args:
        model: a model wrapped by `primeify.wrap` (its base weights frozen).
        forward: ``forward(model, images) -> {name: tensor}``, the adapter's way to run the model.
        dataset: samples with ``images`` (S, 3, H, W) in [0, 1].
        distill: the recipe's ``distill`` section.
        out_dir: where checkpoints and ``log.jsonl`` go.
        batch_size: samples per optimizer micro-step, over all processes together.
        accelerator: an `accelerate.Accelerator`; one is made (mixed precision per the recipe) if None.
        workers: loader processes per training process that read the samples ahead of the step (0: the step's
            own thread reads them), or ``"auto"`` (the recipe's ``data.workers``, see `_resolve_workers`). With
            workers the dataset must pickle where processes start by spawning (not Linux's fork), and a sample
            must be a function of its index (as `SyntheticScenes` and `ImageSequences` are), not of a global RNG.
    """

    def __init__(self, model: nn.Module, forward: Callable[[nn.Module, Tensor], dict[str, Tensor]], dataset: SizedDataset,
                 distill: dict[str, Any], out_dir: str | Path, *, batch_size: int = 1, accelerator: Any = None,
                 workers: int | str = 0) -> None:
        if not prime_layers(model):
            raise ValueError("Distiller needs a wrapped model: call primeify.wrap(model) first")
        self.forward_fn, self.dataset, self.cfg = forward, dataset, distill
        self.out_dir = Path(out_dir)
        self.accelerator = accelerator or _make_accelerator(distill["mixed_precision"])
        world = self.accelerator.num_processes
        if batch_size % world:
            raise InputError(f"batch size {batch_size} is not divisible by the {world} processes")
        self.batch_size, self.local_batch = batch_size, batch_size // world
        self.workers = _resolve_workers(workers, self.accelerator.device)
        self.batches_per_epoch = len(dataset) // batch_size
        if self.batches_per_epoch == 0:
            raise InputError(f"{len(dataset)} training samples are fewer than one batch of {batch_size}")
        self.log_file = self.out_dir / "log.jsonl"
        self.raw_model = model
        if distill["stage2"]["train_exact_projections"] and not self.projections():
            raise InputError("distill.stage2.train_exact_projections needs layers with projections of their own: wrap the "
                             "model with config={'tuned_projections': True, ...}")
        _float32_masters(prime_layers(model))

    # -- schedule ----------------------------------------------------------------------------------
    def stage_steps(self, stage: str) -> int:
        """Optimizer steps of ``stage``: epochs x batches / accumulation, capped by max_steps."""
        cfg = self.cfg[stage]
        steps = cfg["epochs"] * self.batches_per_epoch // cfg["grad_accum"]
        return min(steps, cfg["max_steps"]) if cfg["max_steps"] else steps

    def _indices(self, stage: str, micro: int) -> list[int]:
        """This process's sample indices for micro-batch ``micro`` of ``stage``."""
        epoch, position = divmod(micro, self.batches_per_epoch)
        g = torch.Generator().manual_seed(derive_seed("data-order", seed=self.cfg["seed"], stage=STAGES.index(stage),
                                                      epoch=epoch))
        order = torch.randperm(len(self.dataset), generator=g).tolist()
        batch = order[position * self.batch_size:(position + 1) * self.batch_size]
        rank = self.accelerator.process_index
        return batch[rank * self.local_batch:(rank + 1) * self.local_batch]

    def _batches(self, stage: str, start: int, stop: int) -> Generator[tuple[list[int], Tensor], None, None]:
        """This process's micro-batches ``start`` to ``stop`` of ``stage``, in `_indices` order: (dataset indices,
        images (b, S, 3, H, W) on the accelerator), read by the workers ahead of the step."""
        cuda = self.accelerator.device.type == "cuda"
        # The loader draws its workers' base seed from ``generator``: without one it would draw from the global
        # RNG, which checkpoints restore, and a run with workers would train differently from one without.
        generator = torch.Generator().manual_seed(derive_seed("data-workers", seed=self.cfg["seed"],
                                                              stage=STAGES.index(stage)))
        loader = DataLoader(_Images(self.dataset), batch_sampler=(self._indices(stage, m) for m in range(start, stop)),
                            num_workers=self.workers, collate_fn=_stack, pin_memory=cuda, generator=generator)
        for indices, images in loader:
            yield indices, images.to(self.accelerator.device, non_blocking=cuda)

    @contextlib.contextmanager
    def _sample_dropout(self, layers: dict[str, PrimeAttention], stage: str, micro: int, indices: list[int]) -> Any:
        """Within: each sample's surrogate dropout is drawn from (seed, stage, micro-batch, dataset index, layer),
        so a batch split over any number of processes drops out as on one, whatever the global RNG holds."""
        for n, layer in enumerate(layers.values()):
            layer.dropout_seeds = [derive_seed("surrogate-dropout", seed=self.cfg["seed"], stage=STAGES.index(stage),
                                               micro=micro, sample=i, layer=n) for i in indices]
        try:
            yield
        finally:
            for layer in layers.values():
                layer.dropout_seeds = None

    # -- the two losses ----------------------------------------------------------------------------
    # Each returns the loss and its terms, detached but still tensors: read (a device sync) once per step, when logged.
    def _stage1_loss(self, model: nn.Module, layers: dict[str, PrimeAttention],
                     images: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        self.forward_fn(model, images)
        policies = [cast(Stage1Policy, layer.policy) for layer in layers.values()]  # set by _set_up
        router = torch.stack([policy.losses["router"] for policy in policies]).mean()
        latent = torch.stack([policy.losses["latent"] for policy in policies]).mean()
        return router + latent, {"router": router.detach(), "latent": latent.detach()}

    def _stage2_loss(self, model: nn.Module, layers: dict[str, PrimeAttention],
                     images: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        target = self.cfg["stage2"]["target"]
        captured: dict[str, list[Tensor]] = {path: [] for path in layers}
        hooks = [layer.register_forward_hook(lambda m, a, out, p=path: captured[p].append(out)) for path, layer in layers.items()]
        try:
            set_policy(self.raw_model, "exact")  # the original model itself: tuned projections are the student's only
            with torch.no_grad():
                teacher = self.forward_fn(model, images)
            set_policy(self.raw_model, "soft", temperature=self.cfg["stage2"]["temperature"], modes=self._stage2_modes(layers))
            student = self.forward_fn(model, images)
        finally:
            for hook in hooks:
                hook.remove()
        terms: dict[str, Tensor] = {}
        if target in ("outputs", "both"):
            keys = [k for k, v in student.items() if v.requires_grad and v.is_floating_point()]
            terms["outputs"] = torch.stack([_normalised_mse(student[k], teacher[k]) for k in keys]).mean()
        if target in ("layers", "both"):
            # each layer ran once in the teacher pass, then once in the student pass
            terms["layers"] = torch.stack([_normalised_mse(outs[1], outs[0]) for outs in captured.values()]).mean()
        loss = cast(Tensor, sum(terms.values()))  # the recipe's target names at least one term
        return loss, {k: v.detach() for k, v in terms.items()}

    def _stage2_modes(self, layers: dict[str, PrimeAttention]) -> tuple[str, ...]:
        """The soft mixture: binary routing mixes mean and exact; else the recipe's mix."""
        if next(iter(layers.values())).config.routing == "binary":
            return BINARY
        return THREE_MODES if self.cfg["stage2"]["mix"] == "all" else PAPER_STAGE2

    def projections(self) -> dict[str, nn.Parameter]:
        """The routed path's tuned q/k/v and output projections (`primeify.layers.tuned`), which stage 2 trains, by model name;
        empty unless the layers were built with ``tuned_projections``."""
        return {f"{path}.{name}": p for path, layer in prime_layers(self.raw_model).items()
                for name, p in layer.prime_parameters().items() if name.startswith("tuned.")}

    def _trainable(self, stage: str, layers: dict[str, PrimeAttention]) -> list[nn.Parameter]:
        """Stage 1: routers and surrogates. Stage 2, as the paper: the surrogate and exact branches (the
        projections when asked), the routers frozen, so thresholds calibrated before it keep their meaning."""
        routers = stage == "stage1" or self.cfg["stage2"]["train_routers"]

        def trains(layer: PrimeAttention, name: str) -> bool:
            if name.startswith("router."):
                return routers
            if name.startswith("surrogate."):
                return layer.surrogate.learns
            return stage == "stage2" and self.cfg["stage2"]["train_exact_projections"]  # the tuned projections

        return [p for layer in layers.values() for name, p in layer.prime_parameters().items() if trains(layer, name)]

    # -- the loop ----------------------------------------------------------------------------------
    def fit(self, resume: str | Path | None = None, before_stage: Callable[[str], None] | None = None) -> list[StageSummary]:
        """Run both stages (from ``resume``: a checkpoint folder, or "latest"); returns per-stage summaries.

        ``before_stage(name)`` runs right before each stage starts (not when a run resumes inside it), e.g.
        to calibrate thresholds after stage 1 so that stage 2 trains at the exported ones. Checkpoints keep
        every layer's thresholds, so a resumed run continues with the ones it had.
        """
        was_training = self.raw_model.training
        point, loaded = self._restore(resume)
        summaries = [StageSummary(**s) for s in point.done] if point else []
        for stage in STAGES[len(summaries):]:
            here = point if point is not None and point.stage == stage else None
            if before_stage is not None and not (here is not None and here.stage_step > 0):
                before_stage(stage)
            if not self._trainable(stage, prime_layers(self.raw_model)):  # e.g. stage 2 of a parameter-free surrogate
                summaries.append(StageSummary(stage, 0))
                continue
            summaries.append(self._run_stage(stage, here, loaded if here is not None else None, summaries))
        self.accelerator.wait_for_everyone()
        set_policy(self.raw_model, "exact")
        self.raw_model.train(was_training)  # the stages put routers and surrogates in train mode (dropout)
        return summaries

    def _restore(self, resume: str | Path | None) -> tuple[ResumePoint | None, dict[str, Any] | None]:
        """The checkpoint's resume point and its tensors (weights, optimizer, RNG); the weights and thresholds
        are put back into the model here."""
        if resume is None:
            return None, None
        path = latest_checkpoint(self.out_dir) if str(resume) == "latest" else Path(resume)
        if path is None:
            raise InputNotFoundError(f"--resume latest: no complete checkpoint in {self.out_dir}")
        loaded = load_checkpoint(path, self.accelerator.process_index)
        point = ResumePoint(**loaded["trainer_state"])
        self._load_weights(loaded["weights"])
        layers = prime_layers(self.raw_model)
        for path_, (low, high) in point.thresholds.items():  # as they were when it was saved
            layers[path_].set_thresholds(low, high)
        return point, loaded

    def _load_weights(self, weights: dict[str, Tensor]) -> None:
        params = dict(self.raw_model.named_parameters())
        unknown = sorted(set(weights) - set(params))
        if unknown:
            raise InputError(f"checkpoint weights {unknown[:4]} are not parameters of this model: another run's output folder?")
        with torch.no_grad():
            for name, value in weights.items():
                params[name].copy_(value)

    def _set_up(self, stage: str) -> _StageRun:
        """Trainable parameters, optimizer, schedule and the prepared model of ``stage``.

        The model is prepared per stage: the parameters that train differ between the stages, and DDP
        registers its gradient hooks for those that require gradients when it wraps the model.
        """
        cfg, layers = self.cfg[stage], prime_layers(self.raw_model)
        for p in self.raw_model.parameters():
            p.requires_grad_(False)
        params = self._trainable(stage, layers)
        for p in params:
            p.requires_grad_(True)
        # Every weight distillation trains, in every checkpoint: stage 2 freezes the routers stage 1 trained.
        saved: dict[str, Tensor] = {f"{path}.{n}": p for path, layer in layers.items()
                                    for n, p in layer.prime_parameters().items()}
        total = self.stage_steps(stage)
        optimizer = torch.optim.AdamW(params, lr=cfg["lr"], weight_decay=cfg["weight_decay"])
        schedule = warmup_cosine(optimizer, cfg["warmup_steps"], total)
        if stage == "stage1":
            for layer in layers.values():  # one policy per layer: each keeps its layer's losses
                layer.policy = Stage1Policy(cfg["peak_weight"], cfg["cos_weight"])
        # The base model runs in eval mode (the teacher must not drop out); only the new modules train.
        self.raw_model.eval()
        for layer in layers.values():
            layer.router.train(), layer.surrogate.train()
        return _StageRun(stage, layers, params, saved, total, optimizer, schedule, self.accelerator.prepare(self.raw_model))

    def _run_stage(self, stage: str, point: ResumePoint | None, loaded: dict[str, Any] | None,
                   done: list[StageSummary]) -> StageSummary:
        from ..progress import Progress

        run, acc = self._set_up(stage), self.accelerator
        start, history, seconds = 0, [], 0.0
        if point is not None:  # resuming inside this stage (or at its start, after the previous one finished)
            tensors = cast(dict[str, Any], loaded)  # loaded with the point
            if point.stage_step:
                run.optimizer.load_state_dict(tensors["optimizer"])
                run.schedule.load_state_dict(cast(dict[str, Any], point.scheduler))  # every checkpoint saves it
            if tensors["rng"] is not None:
                set_rng_state(tensors["rng"])
            start, history, seconds = point.stage_step, point.history, point.seconds
            self._truncate_log(point.global_step)
        offset = self._stage_offset(stage)
        began = time.perf_counter() - seconds
        bar = Progress(run.total, start, stage, disable=not acc.is_main_process)
        accum = self.cfg[stage]["grad_accum"]  # micro-batches per step
        # closing: the workers stop with the stage, also when a step raises
        with contextlib.closing(self._batches(stage, start * accum, run.total * accum)) as batches:
            for step in range(start, run.total):
                terms = self._train_step(run, step, batches)
                history = [*history[-9:], terms]  # the last 10 steps, for the summary
                global_step = offset + step + 1
                bar.update(1)
                bar.set_postfix({k: f"{v:.4f}" for k, v in terms.items()})
                if acc.is_main_process and global_step % self.cfg["log_every"] == 0:
                    append_jsonl(self.log_file, {"stage": stage, "step": step + 1, "global_step": global_step,
                                                 "lr": run.schedule.get_last_lr()[0], "time": time.perf_counter() - began,
                                                 **terms})
                if global_step % self.cfg["checkpoint_every"] == 0 or step + 1 == run.total:
                    self._checkpoint(run, step + 1, global_step, history, time.perf_counter() - began, done)
        bar.close()
        return _summarise(stage, run.total, history, time.perf_counter() - began)

    def _train_step(self, run: _StageRun, step: int, batches: Iterator[tuple[list[int], Tensor]]) -> dict[str, float]:
        """One optimizer step over ``grad_accum`` micro-batches, taken from ``batches`` (`_batches` from this
        step's first micro-batch on); the batch's loss terms (over all processes)."""
        acc, cfg = self.accelerator, self.cfg[run.stage]
        loss_fn = self._stage1_loss if run.stage == "stage1" else self._stage2_loss
        sums: dict[str, Tensor] = {}
        for micro in range(cfg["grad_accum"]):
            index = step * cfg["grad_accum"] + micro  # of the micro-batch in the stage
            indices, images = next(batches)  # micro-batch ``index``: the dropout is keyed by these dataset indices
            sync = micro == cfg["grad_accum"] - 1
            with (contextlib.nullcontext() if sync else acc.no_sync(run.model)), acc.autocast(), \
                    self._sample_dropout(run.layers, run.stage, index, indices):
                loss, terms = loss_fn(run.model, run.layers, images)
                acc.backward(loss / cfg["grad_accum"])
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + v.float() / cfg["grad_accum"]
        if cfg["max_grad_norm"]:
            acc.clip_grad_norm_(run.params, cfg["max_grad_norm"])
        run.optimizer.step()
        run.schedule.step()
        run.optimizer.zero_grad(set_to_none=True)
        values = torch.stack(list(sums.values()))
        if acc.num_processes > 1:  # the loss of the whole batch, not of this process's part
            values = acc.reduce(values, "mean")
        return dict(zip(sums, values.tolist()))  # the step's one device sync

    def _checkpoint(self, run: _StageRun, stage_step: int, global_step: int, history: list[dict[str, float]],
                    seconds: float, done: list[StageSummary]) -> None:
        point = ResumePoint(run.stage, stage_step, global_step, history, seconds, run.schedule.state_dict(),
                            [vars(d) for d in done],
                            {p: list(la.thresholds) for p, la in run.layers.items()})
        if stage_step == run.total:  # a finished stage resumes at the start of the next one
            summary = _summarise(run.stage, stage_step, history, seconds)
            point = dataclasses.replace(point, stage=_next_stage(run.stage), stage_step=0, history=[], seconds=0.0,
                                        done=[*point.done, vars(summary)])
        checkpoint_all_processes(self.accelerator, self.out_dir, global_step, weights=run.saved, optimizer=run.optimizer,
                                 trainer_state=dataclasses.asdict(point), keep=self.cfg["keep_checkpoints"])

    def _stage_offset(self, stage: str) -> int:
        return sum(self.stage_steps(s) for s in STAGES[:STAGES.index(stage)])

    def _truncate_log(self, global_step: int) -> None:
        if self.accelerator.is_main_process:
            truncate_jsonl(self.log_file, "global_step", global_step)


def _summarise(stage: str, steps: int, history: list[dict[str, float]], seconds: float) -> StageSummary:
    losses = {k: sum(h[k] for h in history) / len(history) for k in history[-1]} if history else {}
    return StageSummary(stage, steps, losses, seconds)


def _next_stage(stage: str) -> str:
    index = STAGES.index(stage) + 1
    return STAGES[index] if index < len(STAGES) else "done"


def _float32_masters(layers: dict[str, PrimeAttention]) -> None:
    """Make every weight distillation trains float32 (as `primeify.wrap` builds them; a model cast after wrapping
    casts them too): AdamW's updates of bfloat16 weights round away. Mixed precision comes from autocast."""
    with torch.no_grad():
        for layer in layers.values():
            for param in layer.prime_parameters().values():
                if param.is_floating_point() and param.dtype != torch.float32:
                    param.data = param.data.float()


class _Images(Dataset):
    """A dataset's images with their index: the workers read and send only what a step uses."""

    def __init__(self, dataset: SizedDataset) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> tuple[int, Tensor]:
        return index, self.dataset[index]["images"]


def _stack(samples: list[tuple[int, Tensor]]) -> tuple[list[int], Tensor]:
    """A micro-batch: its dataset indices and its images stacked to (b, S, 3, H, W)."""
    return [i for i, _ in samples], torch.stack([images for _, images in samples])


def _resolve_workers(workers: int | str, device: torch.device) -> int:
    """Loader processes per training process for ``workers`` (a count, or ``"auto"``).

    ``auto``: none when training on the CPU, where the step's threads already use every core and reading a
    sample is cheap beside the step; on an accelerator, the cores this process may use (shared with the other
    training processes on the machine) less one for the training loop, at most 4 (enough to decode and render
    ahead of a step; each worker holds ``prefetch_factor`` batches).

    Args:
        workers: the recipe's ``data.workers``.
        device: the device the training runs on.
    """
    if isinstance(workers, int) and not isinstance(workers, bool) and workers >= 0:
        return workers
    if workers != "auto":
        raise InputError(f"workers must be a count >= 0 or 'auto', got {workers!r}")
    if device.type == "cpu":
        return 0
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    per_process = cores // int(os.environ.get("LOCAL_WORLD_SIZE", "1"))  # torchrun's processes on this machine
    return max(0, min(4, per_process - 1))


def _make_accelerator(mixed_precision: str) -> Any:
    from accelerate import Accelerator

    gpu = torch.cuda.is_available()
    if mixed_precision == "auto":
        mixed_precision = "bf16" if gpu else "no"
    # cpu=True is what makes accelerate see a torchrun launch on CPUs as MULTI_CPU (gloo).
    return Accelerator(mixed_precision=mixed_precision, cpu=not gpu)
