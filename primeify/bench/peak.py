"""Peak CPU memory of one forward pass, measured in a fresh process.

In the benchmark's own process the allocator keeps what earlier runs freed, so a later run's peak
barely shows in the resident set (rows read 0 MiB). A fresh process per measurement builds the same
model (`prepare_bench`), resets the kernel's high-water mark, runs one forward and reports how far
the resident set rose above the built model: the memory that forward needs, on top of the weights.

    python -m primeify.bench.peak '{"model": {...prepare_bench kwargs...}, "frames": 8, "which": "prime",
                                    "dtype": "float32", "lean": false}'

prints one JSON line ``{"peak_bytes": ..., "model_bytes": ...}``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

__all__ = ["measure_peak", "peak_in_subprocess", "memory_curve", "format_memory_curve"]


def _status(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
    raise KeyError(field)


def measure_peak(model: dict[str, Any], frames: int, which: str, dtype: str = "float32",
                 lean: bool = False) -> dict[str, int]:
    """Build the model, then the peak resident memory one forward of ``which`` ("original" or "prime") adds
    (``lean``: the adapter's `lean_forward`)."""
    import contextlib

    import torch

    from .model import Swapper, bench_images
    from .setup import prepare_bench

    bench = prepare_bench(**model)
    swap = Swapper(bench.model)
    swap.use(which)
    images = bench_images(frames, bench.height, bench.width, torch.device(model.get("device", "cpu")))
    cast = torch.bfloat16 if dtype == "bfloat16" else None
    autocast = torch.autocast("cpu", dtype=cast) if cast is not None else contextlib.nullcontext()
    Path("/proc/self/clear_refs").write_text("5")  # the high-water mark starts again from here
    before = _status("VmRSS")
    forward = bench.adapter.lean_forward if lean else bench.adapter.forward
    with torch.inference_mode(), autocast:
        forward(bench.model, images)
    return {"peak_bytes": max(0, _status("VmHWM") - before), "model_bytes": before}


def peak_in_subprocess(model: dict[str, Any], frames: int, which: str, dtype: str = "float32", lean: bool = False,
                       threads: int | None = None, timeout: float = 3600) -> int | None:
    """`measure_peak` in a fresh Python process; None when the platform cannot tell (no /proc) or it failed."""
    payload = json.dumps({"model": model, "frames": frames, "which": which, "dtype": dtype, "lean": lean,
                          "threads": threads})
    result = subprocess.run([sys.executable, "-m", "primeify.bench.peak", payload], capture_output=True, text=True,
                            timeout=timeout)
    if result.returncode != 0:
        return None
    return int(json.loads(result.stdout.strip().splitlines()[-1])["peak_bytes"])


def memory_curve(model: dict[str, Any], frames: list[int], dtype: str = "float32", lean: bool = False,
                 threads: int | None = None, log: Any = None) -> list[dict[str, Any]]:
    """Peak memory above the weights of the original and of Prime at each frame count, a fresh process per figure.

    A variant whose process fails (killed for memory, most often) gets None there and is not run at larger
    frame counts: the curve goes as far as the machine allows, for each variant on its own.

    Returns:
        One row per frame count: ``frames``, ``original_bytes`` and ``prime_bytes`` (None: failed or skipped).
    """
    rows: list[dict[str, Any]] = []
    alive = {"original": True, "prime": True}
    for count in sorted(frames):
        row: dict[str, Any] = {"frames": count}
        for which in ("original", "prime"):
            peak = peak_in_subprocess(model, count, which, dtype, lean, threads=threads) if alive[which] else None
            alive[which] = alive[which] and peak is not None
            row[f"{which}_bytes"] = peak
        rows.append(row)
        if log is not None:
            log(row)
        if not any(alive.values()):
            break
    return rows


def format_memory_curve(rows: list[dict[str, Any]], header: bool = True) -> str:
    """frames | original | Prime | original / Prime, in GiB (``-``: failed, most often out of memory)."""
    def gib(value: int | None) -> str:
        return f"{value / 2**30:>9.2f}" if value is not None else f"{'-':>9}"

    lines = [f"{'frames':>6} {'original':>9} {'Prime':>9} {'ratio':>6}  (GiB above the weights)"] if header else []
    for r in rows:
        o, p = r["original_bytes"], r["prime_bytes"]
        ratio = f"{o / p:>5.2f}x" if o and p else f"{'-':>6}"
        lines.append(f"{r['frames']:>6} {gib(o)} {gib(p)} {ratio}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    import torch

    settings = json.loads(argv[0])
    if settings.get("threads"):
        torch.set_num_threads(settings["threads"])
    try:
        out = measure_peak(settings["model"], settings["frames"], settings["which"], settings.get("dtype", "float32"),
                           settings.get("lean", False))
    except (OSError, KeyError) as exc:  # no /proc (not Linux): the caller reports no figure
        print(f"primeify.bench.peak: cannot measure here ({exc})", file=sys.stderr)
        return 1
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
