"""``min_tokens: auto``: the token count from which routing pays, measured on the device that runs the model.

Below some sequence length a routed layer is slower than the original (the router, the surrogate and the
gathers cost more than the quadratic attention they save), and that length depends on the device, the dtype,
the layer's width and its exact share: about 1100 tokens on a 2-core CPU, several thousand on a GPU. A number
measured on one machine is wrong on the next, so ``auto`` measures it where the model runs: the first routed
forward on a (device, dtype) times one layer of the same shape, original against Prime at the artifact's mode
mix (`primeify.bench.layer.bench_layer`), on a doubling ladder of lengths, and takes the crossover. The result
is kept per device in memory and, for a model loaded from an artifact, in ``min_tokens.json`` beside its weights,
and a line on stderr says what was measured.
"""

from __future__ import annotations

import json
import platform
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from ..files import write_json

if TYPE_CHECKING:
    from .attention import PrimeAttention

__all__ = ["AutoGate", "AUTO", "CACHE_NAME", "LADDER", "device_key"]

AUTO = "auto"
CACHE_NAME = "min_tokens.json"
LADDER = (256, 512, 1024, 2048, 4096, 8192, 16384)  # below its first rung routing is taken never to pay
_CONFIRM = 2  # rungs in a row where routing pays before the ladder stops climbing


def device_key(device: torch.device, dtype: torch.dtype, dim: int, heads: int, exact: float) -> str:
    """What the crossover depends on: the device's model, the dtype, the layer's shape and its exact share."""
    if device.type == "cuda":
        name = torch.cuda.get_device_name(device)
    else:
        name = f"{_cpu_model()}, {torch.get_num_threads()} threads"
    return f"{device.type}: {name} | {str(dtype).removeprefix('torch.')} | dim {dim}, {heads} heads, exact {exact:.3f}"


def _cpu_model() -> str:
    """The CPU's model name (Linux), else the platform's processor string."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        lines = []
    names = [line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")]
    return names[0] if names else platform.processor() or platform.machine()


class AutoGate:
    """The measured ``min_tokens`` of a wrapped model's layers, one per `device_key`, shared by all its layers.

    Args:
        cache: the JSON file that keeps the measurements across processes (None: memory only).
        fractions: the mode mix (mean, surrogate, exact[, strided]) to time Prime at: the artifact's held-out mix.
        log: where the one line per measurement goes (stderr by default).
    """

    def __init__(self, cache: Path | None = None, fractions: tuple[float, ...] = (0.5, 0.42, 0.08),
                 log: Callable[[str], None] | None = None) -> None:
        self.cache, self.fractions = cache, fractions
        self.log = log or (lambda line: print(line, file=sys.stderr))
        self.values: dict[str, int] = {}

    def min_tokens(self, layer: PrimeAttention, device: torch.device, dtype: torch.dtype) -> int:
        """The gate of ``layer`` on ``device`` in ``dtype``: measured once, then read back."""
        dim, heads = layer.num_heads * layer.router.head_dim, layer.num_heads
        key = device_key(device, dtype, dim, heads, self.fractions[2])
        if key not in self.values:
            stored = self._read().get(key)
            if isinstance(stored, dict) and isinstance(stored.get("min_tokens"), int):
                self.values[key] = stored["min_tokens"]
            else:  # not measured here yet (or a damaged entry): measure, without touching the caller's RNG
                with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
                    self.values[key], record = self._measure(layer, dim, heads, device, dtype)
                self._write(key, record)
        return self.values[key]

    def _measure(self, layer: PrimeAttention, dim: int, heads: int, device: torch.device,
                 dtype: torch.dtype) -> tuple[int, dict[str, Any]]:
        from ..bench.layer import bench_layer

        qk_norm = getattr(layer.base, "q_norm", None) is not None
        rope = getattr(layer.base, "rope", None) is not None
        rows: list[dict[str, Any]] = []
        measured: list[int] = []  # the lengths timed without error
        paying = 0  # rungs in a row, up to the last measured one, where routing paid
        for tokens in LADDER:
            row = bench_layer([tokens], dim=dim, heads=heads, fractions=self.fractions, qk_norm=qk_norm, rope=rope,
                              repeats=3, device=str(device), dtype=dtype)[0]
            rows.append({"tokens": tokens, "original_s": row.original_s, "prime_s": row.prime_s, "error": row.error})
            if row.error is not None:  # out of memory: the longer rungs would be too
                break
            measured.append(tokens)
            paying = paying + 1 if row.speedup is not None and row.speedup > 1.0 else 0
            if paying == _CONFIRM:
                break
        longest = measured[-1] if measured else 0
        value = measured[-paying] if paying else 2 * max(longest, LADDER[0])
        where = (f"routing pays from {value} tokens on" if paying else
                 f"routing paid at no measured length up to {longest}: exact below {value}")
        self.log(f"primeify: min_tokens auto, measured on {device.type} ({str(dtype).removeprefix('torch.')}): {where}"
                 f"{f'; kept in {self.cache}' if self.cache is not None else ''}")
        return value, {"min_tokens": value, "rows": rows}

    def _read(self) -> dict[str, Any]:
        if self.cache is None or not self.cache.is_file():
            return {}
        try:
            data = json.loads(self.cache.read_text())
        except (OSError, json.JSONDecodeError):
            return {}  # a damaged cache is measured again and rewritten
        return data if isinstance(data, dict) else {}

    def _write(self, key: str, record: dict[str, Any]) -> None:
        if self.cache is None:
            return
        try:
            write_json(self.cache, {**self._read(), key: record})
        except OSError:  # a read-only artifact: the measurement is kept in memory
            self.cache = None
