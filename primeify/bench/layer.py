"""`primeify bench layer`: one global-attention layer, original vs Prime vs the floor, token count by token count.

The floor is `FloorAttention` (the same definition `bench` uses for whole models): the q/k/v projection of
every head with the layer's q/k norm and RoPE (the router reads every head's q and k), exact attention for
the exact heads only, and the output projection. The gap between the Prime layer and the floor is
primeify's own overhead (router, surrogate, mean pooling, gathers and merge); the gap between the original
and the floor is what routing can win. Over a sweep of token counts the floor grows linearly plus the exact
heads' quadratic share, the original quadratically with every head: `loglog_slopes` says which one Prime follows.

With ``probe`` the measured criterion gets its own column: the layer under `ProbePolicy` (its default rows and
modes, mean pooling and the strided mode), its budget set on each row's input to the fixed mix's exact share,
so its time includes the probe rows' cost and its mix (``probe_counts``) is what the probe chose.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, cast

import torch

from ..evaluate.calibrate import budget_for
from ..layers.attention import PrimeAttention
from ..layers.modes import Mode, split_counts
from ..layers.policy import FixedPolicy, StaticPolicy
from ..layers.probe_policy import ProbePolicy
from ..layers.reference import ReferenceAttention, grid_positions
from ..layers.spec import AttentionSpec
from .floor import FloorAttention
from .model import _is_oom
from .timing import median_times, ratio

__all__ = ["LayerBenchResult", "bench_layer", "format_layer_bench", "crossover", "loglog_slopes", "VARIANTS"]

VARIANTS = ("original", "prime", "floor")


@dataclass
class LayerBenchResult:
    """One token count of `bench_layer`: median seconds of each variant, or the error that stopped the row."""

    tokens: int
    dim: int
    heads: int
    counts: tuple[int, ...]  # heads per mode (mean, surrogate, exact[, strided])
    original_s: float | None = None
    prime_s: float | None = None
    floor_s: float | None = None  # FloorAttention at the fixed policy's exact-head count
    error: str | None = None  # e.g. out of memory: no timings
    static_s: float | None = None  # the same mix as a static plan (with ``static``)
    compiled_s: float | None = None  # that static layer under torch.compile (with ``compile``)
    probe_s: float | None = None  # the layer under the probe criterion at the same exact share (with ``probe``)
    probe_counts: tuple[int, ...] | None = None  # heads per mode (Mode order) the probe chose

    @property
    def speedup(self) -> float | None:
        return ratio(self.original_s, self.prime_s)

    @property
    def over_floor(self) -> float | None:
        """Prime's time over the floor's: 1 would be no overhead at all."""
        return ratio(self.prime_s, self.floor_s)

    @property
    def floor_speedup(self) -> float | None:
        """The original's time over the floor's: the most routing could give at this mix."""
        return ratio(self.original_s, self.floor_s)

    @property
    def static_over_floor(self) -> float | None:
        return ratio(self.static_s, self.floor_s)

    @property
    def compiled_over_floor(self) -> float | None:
        return ratio(self.compiled_s, self.floor_s)

    @property
    def probe_speedup(self) -> float | None:
        return ratio(self.original_s, self.probe_s)

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "speedup": self.speedup, "prime_over_floor": self.over_floor,
                "floor_speedup": self.floor_speedup, "probe_speedup": self.probe_speedup}


def bench_layer(
    tokens: list[int],
    *,
    dim: int = 1024,
    heads: int = 16,
    fractions: tuple[float, ...] = (0.5, 0.42, 0.08),
    qk_norm: bool = False,
    rope: bool = False,
    warmup: int = 1,
    repeats: int = 5,
    device: str = "cpu",
    dtype: torch.dtype = torch.float32,
    seed: int = 0,
    static: bool = False,
    compile: bool = False,
    probe: bool = False,
    log: Callable[[LayerBenchResult], None] | None = None,
) -> list[LayerBenchResult]:
    """Time one layer at each token count three ways in the same run (median after warm-up, round-robin).

    A token count that runs out of memory gives a row with ``error`` set; the rows measured before it are kept
    and the sweep goes on.

    Args:
        tokens: the sequence lengths to measure, in order.
        dim: model width C.
        heads: attention heads H.
        fractions: the fixed policy's head fractions (mean, surrogate, exact[, strided]).
        qk_norm: per-head LayerNorm on q and k (as VGGT), in all three variants.
        rope: 2-D RoPE on q and k (as VGGT, Pi3), in all three variants.
        warmup: untimed calls of each variant first.
        repeats: timed calls of each variant (the median is reported).
        device: where to run.
        dtype: of the weights and the input.
        seed: of the weights and the input.
        static: also time the mix as a static plan (`StaticPolicy`: no routing decision).
        compile: also time that static layer under ``torch.compile`` (one graph without RoPE, whose tables are sized
            from the positions; compiled once per token count, before the timed calls).
        probe: also time the layer under the probe criterion, its budget set on each row's input to the same exact
            share (the probe's observing pass untimed).
        log: called with each row as soon as it is measured.
    """
    torch.manual_seed(seed)
    base = ReferenceAttention(dim, heads, qk_norm=qk_norm, rope=rope, device=device, dtype=dtype).eval()
    prime = PrimeAttention(base, AttentionSpec()).eval()
    policy = FixedPolicy(fractions)
    prime.policy = policy
    counts = split_counts(heads, policy.fractions)
    floor = FloorAttention(prime, counts[2]).eval()
    variants: dict[str, torch.nn.Module] = {"original": base, "prime": prime, "floor": floor}
    if static or compile:
        fixed = copy.deepcopy(prime)  # the same weights, its own policy
        fixed.policy = StaticPolicy(sum(((Mode(m),) * n for m, n in enumerate(counts)), ()))  # counts in Mode order
        if static:
            variants["static"] = fixed
        if compile:
            variants["compiled"] = cast(torch.nn.Module, torch.compile(fixed, fullgraph=not rope))
    measured = copy.deepcopy(prime) if probe else None  # the same weights, the probe's policy
    if measured is not None:
        variants["probe"] = measured
    rows = []
    for n in tokens:
        row = LayerBenchResult(n, dim, heads, counts)
        try:
            x, pos = _inputs(n, dim, rope, device, dtype)
            with torch.inference_mode():
                if compile:
                    variants["compiled"](x, pos=pos)  # compiles for this length, untimed
                if measured is not None:
                    _set_probe_budget(measured, x, pos, counts[2] / heads)
                times = median_times({name: _call(module, x, pos) for name, module in variants.items()},
                                     warmup=warmup, repeats=repeats, device=device)
            row.original_s, row.prime_s, row.floor_s = (times[name] for name in VARIANTS)
            row.static_s, row.compiled_s, row.probe_s = times.get("static"), times.get("compiled"), times.get("probe")
            if measured is not None and measured.last_modes is not None:
                row.probe_counts = tuple(torch.bincount(measured.last_modes.flatten(), minlength=len(Mode)).tolist())
        except Exception as exc:  # noqa: BLE001 - an out-of-memory row is reported, the others kept
            if not _is_oom(exc):
                raise
            row.error = f"out of memory ({type(exc).__name__})"
            if torch.device(device).type == "cuda":
                torch.cuda.empty_cache()
        rows.append(row)
        if log is not None:
            log(row)
    return rows


def _set_probe_budget(layer: PrimeAttention, x: torch.Tensor, pos: torch.Tensor | None, exact_share: float) -> None:
    """Give ``layer`` the probe policy whose budget sends ``exact_share`` of its heads on ``x`` to exact attention."""
    layer.policy = ProbePolicy(observe=True)
    layer(x, pos=pos)
    errors = cast(ProbePolicy, layer.policy).best_error(cast(torch.Tensor, layer.last_probe_errors)).flatten().float()
    layer.policy = ProbePolicy(budget=budget_for(errors.sort().values.cpu(), exact_share))


def _inputs(tokens: int, dim: int, rope: bool, device: str, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor | None]:
    """x (1, N, C) and, with RoPE, the positions (1, N, 2) of a near-square patch grid."""
    x = torch.randn(1, tokens, dim, device=device, dtype=dtype)
    side = max(1, int(tokens**0.5))
    pos = grid_positions(1, 1, side, tokens // side + 1)[:, :tokens].to(device) if rope else None
    return x, pos


def _call(module: torch.nn.Module, x: torch.Tensor, pos: torch.Tensor | None) -> Callable[[], object]:
    return lambda: module(x, pos=pos)


def loglog_slopes(results: list[LayerBenchResult]) -> dict[str, float | None]:
    """Least-squares slope of log(seconds) against log(tokens) of each variant over the measured rows.

    About 1 is linear in the tokens, 2 quadratic; None with fewer than two distinct token counts measured.
    """
    slopes: dict[str, float | None] = {}
    for name in VARIANTS:
        points = [(math.log(r.tokens), math.log(t)) for r in results if (t := getattr(r, f"{name}_s"))]
        xs = [p[0] for p in points]
        if len(set(xs)) < 2:
            slopes[name] = None
            continue
        mx, my = sum(xs) / len(xs), sum(p[1] for p in points) / len(points)
        slopes[name] = sum((x - mx) * (y - my) for x, y in points) / sum((x - mx) ** 2 for x in xs)
    return slopes


def _cell(value: float | None, width: int, spec: str, unit: str = "") -> str:
    return f"{'-':>{width}}" if value is None else f"{value:{spec}}{unit}".rjust(width)


def format_layer_bench(results: list[LayerBenchResult], header: bool = True, static: bool = False,
                       compiled: bool = False, probe: bool = False) -> str:
    """The sweep as a table; ``static`` / ``compiled`` add the static plan's columns (seconds and over the floor),
    ``probe`` the probe criterion's (its mix m/s/e/strided, seconds and speedup)."""
    extra = (f" {'static s':>9} {'static/floor':>13}" if static else "") + (
        f" {'compiled s':>11} {'compiled/floor':>15}" if compiled else "") + (
        f" {'probe m/s/e/st':>15} {'probe s':>9} {'probe speedup':>14}" if probe else "")
    title = (f"{'tokens':>7} {'heads m/s/e':>12} {'original s':>11} {'prime s':>9} {'floor s':>9} "
             f"{'speedup':>8} {'prime/floor':>12} {'floor speedup':>14}{extra}  note")
    lines = [title, "-" * len(title)] if header else []
    for r in results:
        mix = "/".join(map(str, r.counts))
        cells = (f" {_cell(r.static_s, 9, '.4f')} {_cell(r.static_over_floor, 13, '.2f', 'x')}" if static else "") + (
            f" {_cell(r.compiled_s, 11, '.4f')} {_cell(r.compiled_over_floor, 15, '.2f', 'x')}" if compiled else "") + (
            f" {'/'.join(map(str, r.probe_counts or ())) or '-':>15} {_cell(r.probe_s, 9, '.4f')} "
            f"{_cell(r.probe_speedup, 14, '.2f', 'x')}" if probe else "")
        lines.append(f"{r.tokens:>7} {mix:>12} {_cell(r.original_s, 11, '.4f')} {_cell(r.prime_s, 9, '.4f')} "
                     f"{_cell(r.floor_s, 9, '.4f')} {_cell(r.speedup, 8, '.2f', 'x')} "
                     f"{_cell(r.over_floor, 12, '.2f', 'x')} {_cell(r.floor_speedup, 14, '.2f', 'x')}{cells}"
                     f"  {r.error or ''}")
    return "\n".join(line.rstrip() for line in lines)


def crossover(results: list[LayerBenchResult]) -> int | None:
    """The smallest measured token count from which Prime is faster than the original at every
    larger measured count: the ``min_tokens`` to configure. None if it never pays."""
    best = None
    for r in sorted((r for r in results if r.error is None), key=lambda r: r.tokens, reverse=True):
        if r.prime_s is None or r.original_s is None or r.prime_s >= r.original_s:
            break
        best = r.tokens
    return best
