"""Which dtype a benchmark runs in: ``auto`` is bfloat16 wherever the hardware runs it natively.

GPUs do. So do CPUs with AMX or AVX512-BF16 (Intel Sapphire Rapids and later, AMD Zen 4 and later):
there a bf16 forward of a ViT-L is several times faster than float32, so timing float32 there would
measure a configuration nobody should run. Elsewhere bf16 is emulated and slower: float32.
"""

from __future__ import annotations

from pathlib import Path

import torch

__all__ = ["DTYPES", "cpu_bf16_support", "resolve_dtype"]

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}
_FLAGS = (("amx_bf16", "AMX-BF16"), ("avx512_bf16", "AVX512-BF16"))  # best first


def cpu_bf16_support(cpuinfo: str | None = None) -> str | None:
    """The CPU's native bf16 instructions ("AMX-BF16", "AVX512-BF16"), or None (none, or not Linux).

    Args:
        cpuinfo: the text of /proc/cpuinfo (read from the system when None).
    """
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return None
    flags = {flag for line in cpuinfo.splitlines() if line.startswith("flags") for flag in line.split(":", 1)[1].split()}
    return next((name for flag, name in _FLAGS if flag in flags), None)


def resolve_dtype(name: str, device: str | torch.device) -> tuple[torch.dtype, str]:
    """The dtype of ``name`` ("auto", "float32", "bfloat16") on ``device``, and why, for the benchmark's header."""
    if name != "auto":
        return DTYPES[name], "as asked"
    if torch.device(device).type == "cuda":
        return torch.bfloat16, "auto: bfloat16 on a GPU"
    native = cpu_bf16_support()
    if native:
        return torch.bfloat16, f"auto: this CPU runs bfloat16 natively ({native})"
    return torch.float32, "auto: float32 (this CPU has no native bfloat16)"
