"""Token chunks for the routed path's inference on the CPU, so that its per-token intermediates stay small.

The router's gating and the surrogate's MLP make per-token intermediates as large as q or several times
larger ((B, H, N, 2h) for the gates). Computed over the whole sequence at once on the CPU, each is a fresh
allocation of tens to hundreds of MiB: the allocator maps it from the OS, every page faults on first
touch, and each elementwise pass goes through main memory; together that costs as much as the matmuls
themselves. Chunks of tokens whose intermediates take a few MiB reuse one buffer that stays in cache.
Accelerators have a caching allocator and pay per kernel launch instead: one chunk there.
"""

from __future__ import annotations

import torch

__all__ = ["CPU_CHUNK_BYTES", "scratch", "token_chunks"]

CPU_CHUNK_BYTES = 8 * 2**20  # of a chunk's largest intermediate: timings flat from 2 to 16 MiB on a 2 MiB-L2 Xeon


def token_chunks(tokens: int, bytes_per_token: int, device: torch.device) -> list[slice]:
    """Slices covering ``range(tokens)`` in order, each with at most `CPU_CHUNK_BYTES` of intermediates on the CPU.

    Args:
        tokens: the sequence length N.
        bytes_per_token: bytes of the largest intermediate per token (all heads or pairs the chunk computes).
        device: where the computation runs; off the CPU, one slice covers everything.
    """
    step = max(1, CPU_CHUNK_BYTES // max(1, bytes_per_token)) if device.type == "cpu" else max(1, tokens)
    return [slice(start, min(tokens, start + step)) for start in range(0, tokens, step)]


def scratch(buffer: torch.Tensor, *shape: int) -> torch.Tensor:
    """A contiguous tensor of ``shape`` on the front of a flat ``buffer`` (allocated once for the largest chunk).

    Args:
        buffer: a 1-D tensor with at least as many elements as ``shape`` has.
        shape: the chunk's shape.
    """
    return buffer[: torch.Size(shape).numel()].view(shape)
