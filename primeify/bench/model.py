"""`primeify bench`: the full forward pass, original vs Prime, frame count by frame count.

Both run in the same process on the same inputs, alternating repeat by repeat (median after
warm-up): the original is the wrapped model with its original attention modules swapped back in
(the very objects `unwrap` would restore), the Prime model the same model with PrimeAttention in
place. Per frame count: latency, speedup, peak memory, FLOPs and the share of the original's time
spent in global attention. A frame count that runs out of memory is reported as such; the rows
already measured are kept.
"""

from __future__ import annotations

import contextlib
import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor, nn

from ..surgery import _replace, min_tokens_set_to, prime_layers
from .measure import count_flops, peak_memory, time_inside

__all__ = ["ModelBenchRow", "bench_model", "calibrated_min_tokens", "format_model_bench"]


@dataclass
class ModelBenchRow:
    frames: int
    tokens: int  # length of the global-attention sequence
    routed: bool  # False below the layers' min_tokens: Prime runs exact attention there
    original_s: float | None = None
    prime_s: float | None = None
    original_peak_bytes: int | None = None
    prime_peak_bytes: int | None = None
    original_flops: int | None = None
    prime_flops: int | None = None
    attention_share: float | None = None  # of the original's time, in the global-attention modules
    error: str | None = None

    @property
    def speedup(self) -> float | None:
        return self.original_s / self.prime_s if self.original_s and self.prime_s else None

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "speedup": self.speedup}


class _Swapper:
    """Switch a wrapped model between its original attention modules and PrimeAttention."""

    def __init__(self, model: nn.Module) -> None:
        self.model = model
        self.primes = prime_layers(model)
        self.originals = {path: layer.base for path, layer in self.primes.items()}

    def use(self, which: str) -> None:
        for path, module in (self.originals if which == "original" else self.primes).items():
            _replace(self.model, path, module)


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
    log: Callable[[ModelBenchRow], None] | None = None,
) -> list[ModelBenchRow]:
    """Time ``forward(model, images)`` for each frame count, original and Prime alternating.

    ``model`` is wrapped, with the policy to measure already set (``fixed`` or ``routed``). With
    ``calibrate``, a row where routing is slower than the original is timed again with its layers
    running exact attention (the ``min_tokens`` gate), so that Prime is never slower; `calibrated_min_tokens`
    then gives the gate these rows imply.
    """
    device_t = torch.device(device)
    swap = _Swapper(model)
    min_tokens = min(layer.min_tokens for layer in swap.primes.values())
    autocast = (torch.autocast(device_t.type, dtype=dtype) if dtype != torch.float32 else contextlib.nullcontext())
    rows = []
    for count in frames:
        tokens = count * tokens_per_frame
        row = ModelBenchRow(count, tokens, tokens >= min_tokens)
        images = torch.rand(1, count, 3, height, width, generator=torch.Generator().manual_seed(count)).to(device_t)

        def run(which: str) -> None:
            swap.use(which)
            forward(model, images)

        def timed() -> tuple[float, float]:
            times: dict[str, list[float]] = {"original": [], "prime": []}
            for i in range(warmup + repeats):
                for which in ("original", "prime"):
                    _sync(device_t)
                    began = time.perf_counter()
                    run(which)
                    _sync(device_t)
                    if i >= warmup:
                        times[which].append(time.perf_counter() - began)
            return statistics.median(times["original"]), statistics.median(times["prime"])

        try:
            with torch.inference_mode(), autocast:
                row.original_s, row.prime_s = timed()
                if calibrate and row.routed and row.prime_s > row.original_s:
                    with min_tokens_set_to(swap.primes.values(), tokens + 1):  # routing does not pay here: run exact
                        row.routed = False
                        row.original_s, row.prime_s = timed()
                        _measure_extras(row, run, forward, model, images, swap, device_t, measure_memory, measure_flops)
                else:
                    _measure_extras(row, run, forward, model, images, swap, device_t, measure_memory, measure_flops)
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


def _measure_extras(row: ModelBenchRow, run: Callable[[str], None], forward: Callable, model: nn.Module,
                    images: Tensor, swap: _Swapper, device: torch.device, memory: bool, flops: bool) -> None:
    """Attention share, peak memory and FLOPs of one row (each one more forward)."""
    swap.use("original")
    row.attention_share = time_inside(lambda: forward(model, images), list(swap.originals.values()), device)
    if memory:
        row.original_peak_bytes = peak_memory(lambda: run("original"), device)
        row.prime_peak_bytes = peak_memory(lambda: run("prime"), device)
    if flops:
        row.original_flops = count_flops(lambda: run("original"))
        row.prime_flops = count_flops(lambda: run("prime"))


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _fmt(value: float | None, spec: str, scale: float = 1.0, unit: str = "") -> str:
    if value is None:
        return f"{'-':>{int(spec[1:].split('.')[0]) + len(unit)}}"
    return f"{value / scale:{spec}}{unit}"


def format_model_bench(rows: list[ModelBenchRow], header: bool = True) -> str:
    title = (f"{'frames':>6} {'tokens':>7} {'original s':>11} {'prime s':>9} {'speedup':>8} {'attn share':>10} "
             f"{'orig MiB':>9} {'prime MiB':>9} {'orig GFLOP':>11} {'prime GFLOP':>11}  note")
    lines = [title, "-" * len(title)] if header else []
    for r in rows:
        note = r.error or ("" if r.routed else "exact attention (below min_tokens)")
        lines.append(f"{r.frames:>6} {r.tokens:>7} {_fmt(r.original_s, '>11.4f')} {_fmt(r.prime_s, '>9.4f')} "
                     f"{_fmt(r.speedup, '>7.2f', unit='x')} {_fmt(r.attention_share, '>9.1%')} "
                     f"{_fmt(r.original_peak_bytes, '>9.1f', 2**20)} {_fmt(r.prime_peak_bytes, '>9.1f', 2**20)} "
                     f"{_fmt(r.original_flops, '>11.2f', 1e9)} {_fmt(r.prime_flops, '>11.2f', 1e9)}  {note}")
    return "\n".join(lines)
