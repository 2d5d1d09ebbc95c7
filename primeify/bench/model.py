"""`primeify bench`: the full forward pass, original vs Prime, frame count by frame count.

Three variants run in the same process on the same inputs, alternating repeat by repeat (median
after warm-up): the original is the wrapped model with its original attention modules swapped back
in (the very objects `unwrap` would restore), the Prime model the same model with PrimeAttention in
place, and the floor the same model with each Prime layer's `FloorAttention` (its q/k/v and exact
heads only, at the mix Prime used). The floor's speedup is the Amdahl limit of that mix on this model:
the most any Prime layer could give, with the rest of the model as it is. Per frame count: latency,
speedup, the limit and the share of it reached, the routing mix, the share of the original's time in
global attention, peak memory and FLOPs. A frame count that runs out of memory is reported as such;
the rows already measured are kept.
"""

from __future__ import annotations

import contextlib
import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, cast

import torch
from torch import Tensor, nn

from ..evaluate.compare import heads_per_mode
from ..layers.attention import PrimeAttention
from ..layers.modes import MODE_NAMES
from ..layers.policy import StaticPolicy
from ..merging.merge_plan import shared_plans
from ..merging.merging import MergedAttention
from ..model.surgery import min_tokens_set_to, mode_counts, prime_layers, replace_module
from .floor import FloorAttention, exact_heads
from .measure import count_flops, peak_memory, time_inside
from .timing import ratio, sync

__all__ = ["ModelBenchRow", "bench_model", "bench_images", "calibrated_min_tokens", "format_model_bench", "Swapper",
           "MemoryProbe"]

# Peak memory of one forward of a row's variant ("original" or "prime"), in bytes, or None (`primeify.bench.peak`).
MemoryProbe = Callable[["ModelBenchRow", str], "int | None"]


@dataclass
class ModelBenchRow:
    frames: int
    tokens: int  # length of the global-attention sequence
    routed: bool  # False below the layers' min_tokens: Prime runs exact attention there
    dtype: str = "float32"  # bfloat16: both models under autocast
    original_s: float | None = None
    prime_s: float | None = None
    floor_s: float | None = None  # Prime layers swapped for their floors: the limit of this mix
    merge_s: float | None = None  # token merging around the original layers (with ``merge``)
    prime_merge_s: float | None = None  # token merging before Prime's routing
    merge_ratio: float | None = None  # the effective share of eligible tokens merged
    static_s: float | None = None  # Prime with each layer frozen to the modes it routed to (with ``static``)
    mix: tuple[float, ...] | None = None  # shares of all heads Prime sent to each mode (Mode order: m / s / e / strided)
    original_peak_bytes: int | None = None
    prime_peak_bytes: int | None = None
    original_flops: int | None = None
    prime_flops: int | None = None
    attention_share: float | None = None  # of the original's time, in the global-attention modules
    error: str | None = None

    @property
    def speedup(self) -> float | None:
        return ratio(self.original_s, self.prime_s)

    @property
    def merge_speedup(self) -> float | None:
        return ratio(self.original_s, self.merge_s)

    @property
    def prime_merge_speedup(self) -> float | None:
        return ratio(self.original_s, self.prime_merge_s)

    @property
    def static_speedup(self) -> float | None:
        return ratio(self.original_s, self.static_s)

    @property
    def limit(self) -> float | None:
        """The floor's speedup: the most any Prime layer could give at this mix (Amdahl)."""
        return ratio(self.original_s, self.floor_s)

    @property
    def of_limit(self) -> float | None:
        """Prime's speedup as a share of the limit."""
        return ratio(self.floor_s, self.prime_s)

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "speedup": self.speedup, "limit": self.limit, "of_limit": self.of_limit,
                "merge_speedup": self.merge_speedup, "prime_merge_speedup": self.prime_merge_speedup,
                "static_speedup": self.static_speedup}


class Swapper:
    """Switch a wrapped model between its original attention modules, PrimeAttention, the floors and, with
    ``merge`` (ratio, special tokens per frame, tokens per frame, layers per shared plan), token merging around
    either."""

    def __init__(self, model: nn.Module, merge: tuple[float, int, int, int] | None = None) -> None:
        self.model = model
        self.primes = prime_layers(model)
        self.originals = {path: layer.base for path, layer in self.primes.items()}
        self.floors: dict[str, nn.Module] = {}
        self.policies = {path: layer.policy for path, layer in self.primes.items()}  # what "prime" runs
        self.static: dict[str, StaticPolicy] = {}
        self.merged: dict[str, dict[str, MergedAttention]] = {}
        if merge is not None:
            merge_ratio, special, tokens, every = merge
            for name, inner in (("merge", self.originals), ("prime+merge", self.primes)):
                shared = shared_plans(every)
                self.merged[name] = {path: MergedAttention(module, self.primes[path].spec, merge_ratio, special,
                                                           tokens_per_frame=tokens, path=path, shared=shared,
                                                           index=index)
                                     for index, (path, module) in enumerate(inner.items())}

    def set_floors(self) -> None:
        """Floors at the exact-head counts of the Prime layers' last forward."""
        self.floors = {path: FloorAttention(layer, exact_heads(layer)) for path, layer in self.primes.items()}

    def set_static(self) -> None:
        """Static plans of the modes each Prime layer gave the first sample in its last forward."""
        self.static = {path: StaticPolicy(tuple(layer.last_modes[0].tolist())) for path, layer in self.primes.items()
                       if layer.last_modes is not None}

    def use(self, which: str) -> None:
        """Put variant ``which`` ("original", "prime", "static", "floor", "merge", "prime+merge") in place."""
        modules: dict[str, nn.Module] | dict[str, PrimeAttention] | dict[str, MergedAttention] = (
            self.originals if which == "original" else self.primes if which in ("prime", "static")
            else self.floors if which == "floor" else self.merged[which])
        for path, module in modules.items():
            replace_module(self.model, path, module)
        for path, layer in self.primes.items():
            layer.policy = self.static.get(path, self.policies[path]) if which == "static" else self.policies[path]


def bench_images(frames: int, height: int, width: int, device: torch.device) -> Tensor:
    """The benchmark's input (1, frames, 3, H, W): uniform noise, the same for a frame count in every process."""
    return torch.rand(1, frames, 3, height, width, generator=torch.Generator().manual_seed(frames)).to(device)


def _is_oom(exc: BaseException) -> bool:
    return isinstance(exc, torch.OutOfMemoryError) or (isinstance(exc, RuntimeError) and "memory" in str(exc).lower())


def bench_model(
    forward: Callable[[nn.Module, Tensor], Any],
    model: nn.Module,
    frames: list[int],
    *,
    height: int,
    width: int,
    tokens_per_frame: int,
    warmup: int = 3,
    repeats: int = 5,
    device: str = "cpu",
    dtype: torch.dtype = torch.float32,
    measure_flops: bool = True,
    measure_memory: bool = True,
    calibrate: bool = False,
    merge: float | None = None,
    merge_every: int = 1,
    static: bool = False,
    special_tokens: int = 0,
    memory_probe: MemoryProbe | None = None,
    log: Callable[[ModelBenchRow], None] | None = None,
) -> list[ModelBenchRow]:
    """Time ``forward(model, images)`` for each frame count, original, Prime and floor alternating.

    ``model`` is wrapped, with the policy to measure already set (``fixed`` or ``routed``). With
    ``calibrate``, a row where routing is slower than the original is timed again with its layers
    running exact attention (the ``min_tokens`` gate), so that Prime is never slower; `calibrated_min_tokens`
    then gives the gate these rows imply. With ``merge`` (a ratio; ``special_tokens`` per frame are never merged),
    token merging (`primeify.merging`) around the original layers and before Prime's routing are timed too,
    ``merge_every`` consecutive layers sharing one plan. With ``static``, Prime with each layer frozen to the modes it
    routed the row's input to (a static plan: no routing decision, the router only for the surrogate heads).
    Peak memory comes from ``memory_probe`` where given (on the CPU:
    a fresh process per measurement, `primeify.bench.peak`), else from this process (exact on a GPU).
    """
    device_t = torch.device(device)
    swap = Swapper(model, None if merge is None else (merge, special_tokens, tokens_per_frame, merge_every))
    gates = [layer.min_tokens for layer in swap.primes.values()]
    if any(isinstance(g, str) for g in gates):
        raise ValueError("bench_model times given gates: set each layer's min_tokens to a count (the bench finds the "
                         "crossover itself with calibrate=True), not 'auto'")
    min_tokens = min(cast(list[int], gates))
    autocast = (torch.autocast(device_t.type, dtype=dtype) if dtype != torch.float32 else contextlib.nullcontext())
    rows = []
    for count in frames:
        tokens = count * tokens_per_frame
        row = ModelBenchRow(count, tokens, tokens >= min_tokens, str(dtype).removeprefix("torch."))
        images = bench_images(count, height, width, device_t)

        def run(which: str) -> None:
            swap.use(which)
            forward(model, images)

        def timed() -> None:
            run("prime")  # the mix the floors copy
            row.mix = _mix(model)
            swap.set_floors()
            if static:
                swap.set_static()
            names = ("original", "prime", *(("static",) if static else ()), "floor", *swap.merged)
            times: dict[str, list[float]] = {name: [] for name in names}
            for i in range(warmup + repeats):
                for which in times:
                    sync(device_t)
                    began = time.perf_counter()
                    run(which)
                    sync(device_t)
                    if i >= warmup:
                        times[which].append(time.perf_counter() - began)
            median = {name: statistics.median(t) for name, t in times.items()}
            row.original_s, row.prime_s, row.floor_s = median["original"], median["prime"], median["floor"]
            row.static_s = median.get("static")
            if swap.merged:
                row.merge_s, row.prime_merge_s = median["merge"], median["prime+merge"]
                ratios = [m.last_effective_ratio for m in swap.merged["merge"].values()]
                row.merge_ratio = min((r for r in ratios if r is not None), default=None)

        def extras() -> None:
            _measure_extras(row, run, forward, model, images, swap, device_t, measure_flops)
            if measure_memory:
                probe = memory_probe or (lambda _, which: peak_memory(lambda: run(which), device_t))
                row.original_peak_bytes, row.prime_peak_bytes = probe(row, "original"), probe(row, "prime")

        try:
            with torch.inference_mode(), autocast:
                timed()
                assert row.original_s is not None and row.prime_s is not None  # set by timed()
                if calibrate and row.routed and row.prime_s > row.original_s:
                    with min_tokens_set_to(swap.primes.values(), tokens + 1):  # routing does not pay here: run exact
                        row.routed = False
                        timed()
                        extras()
                else:
                    extras()
        except Exception as exc:  # noqa: BLE001 - an out-of-memory row is reported, the others kept
            if not _is_oom(exc):
                swap.use("prime")
                raise
            row.error = f"out of memory ({type(exc).__name__})"
            if device_t.type == "cuda":
                torch.cuda.empty_cache()
        finally:
            swap.use("prime")
        rows.append(row)
        if log is not None:
            log(row)
    return rows


def calibrated_min_tokens(rows: list[ModelBenchRow]) -> int | None:
    """The smallest token count from which every measured row kept routing (None if none did)."""
    best = None
    for row in sorted((r for r in rows if r.error is None), key=lambda r: r.tokens, reverse=True):
        if not row.routed:
            break
        best = row.tokens
    return best


def _mix(model: nn.Module) -> tuple[float, ...]:
    """Shares of all heads of all layers in each mode (`Mode` order: mean, surrogate, exact, strided), in the last
    forward."""
    heads = heads_per_mode(mode_counts(model))
    total = max(1, sum(heads.values()))
    return tuple(heads[m] / total for m in MODE_NAMES)


def _measure_extras(row: ModelBenchRow, run: Callable[[str], None], forward: Callable, model: nn.Module,
                    images: Tensor, swap: Swapper, device: torch.device, flops: bool) -> None:
    """Attention share and FLOPs of one row (each one more forward)."""
    swap.use("original")
    row.attention_share = time_inside(lambda: forward(model, images), list(swap.originals.values()), device)
    if flops:
        row.original_flops = count_flops(lambda: run("original"))
        row.prime_flops = count_flops(lambda: run("prime"))


def _fmt(value: float | None, spec: str, scale: float = 1.0, unit: str = "") -> str:
    if value is None:
        return f"{'-':>{int(spec[1:].split('.')[0]) + len(unit)}}"
    return f"{value / scale:{spec}}{unit}"


def format_model_bench(rows: list[ModelBenchRow], header: bool = True, merging: bool | None = None,
                       static: bool | None = None) -> str:
    """The table: speedup against the limit of the mix (floor), the mix (mean/surrogate/exact/strided %), the static plan's
    speedup, with merging the speedups of merging alone and of merging before Prime, attention's share.
    ``merging`` / ``static``: whether those columns are there (default: where a row has them)."""
    merging = any(r.merge_s is not None for r in rows) if merging is None else merging
    static = any(r.static_s is not None for r in rows) if static is None else static
    extra = (f" {'static':>7}" if static else "") + (f" {'merge':>7} {'both':>7}" if merging else "")
    title = (f"{'frames':>6} {'tokens':>7} {'original s':>11} {'prime s':>9} {'floor s':>9} {'speedup':>8} {'limit':>7} "
             f"{'of limit':>8} {'mix m/s/e/st %':>14}{extra} {'attn share':>10} "
             f"{'orig MiB':>9} {'prime MiB':>9} {'orig GFLOP':>11} {'prime GFLOP':>11}  note")
    lines = [title, "-" * len(title)] if header else []
    for r in rows:
        note = r.error or ("" if r.routed else "exact attention (below min_tokens)")
        mix = "/".join(f"{100 * m:.0f}" for m in r.mix) if r.mix else "-"
        both = ((f" {_fmt(r.static_speedup, '>6.2f', unit='x')}" if static else "")
                + (f" {_fmt(r.merge_speedup, '>6.2f', unit='x')} {_fmt(r.prime_merge_speedup, '>6.2f', unit='x')}"
                   if merging else ""))
        lines.append(f"{r.frames:>6} {r.tokens:>7} {_fmt(r.original_s, '>11.4f')} {_fmt(r.prime_s, '>9.4f')} "
                     f"{_fmt(r.floor_s, '>9.4f')} {_fmt(r.speedup, '>7.2f', unit='x')} {_fmt(r.limit, '>6.2f', unit='x')} "
                     f"{_fmt(r.of_limit, '>7.0%')} {mix:>14}{both} {_fmt(r.attention_share, '>9.1%')} "
                     f"{_fmt(r.original_peak_bytes, '>9.1f', 2**20)} {_fmt(r.prime_peak_bytes, '>9.1f', 2**20)} "
                     f"{_fmt(r.original_flops, '>11.2f', 1e9)} {_fmt(r.prime_flops, '>11.2f', 1e9)}  {note}")
    return "\n".join(lines)
