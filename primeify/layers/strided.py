"""The strided mode's keys: every frame's special tokens, and every ``stride``-th patch token of each frame.

A strided head runs exact softmax for every query, but over a reduced set of keys and values: the camera and
register tokens stay (they stand for themselves), the patch tokens of each frame are subsampled by the stride,
and each kept patch key stands for the ``stride`` patches around it, so its logit gets ``log(stride)`` (its
weight counted ``stride`` times). Every query keeps its own attention pattern, at about N x N / stride. AVGGT and
Spark3R report little loss from such key/value reduction in VGGT's global attention when every query is kept.

Without the frame layout (tokens per frame, special tokens: set per forward by `primeify.wrap` for adapters that
know it) every ``stride``-th token of the sequence is kept, each with the same bias.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["strided_keys"]


def strided_keys(tokens: int, stride: int, tokens_per_frame: int | None = None, special: int = 0,
                 device: torch.device | str = "cpu") -> tuple[Tensor, Tensor]:
    """The kept key indices (K,) and their logit biases (K,) float32 of a sequence of ``tokens`` tokens.

    Args:
        tokens: N, the sequence length.
        stride: keep every ``stride``-th patch token (1: every key, no bias).
        tokens_per_frame: P, tokens per frame, special tokens first (None: the layout is unknown).
        special: special tokens at the start of each frame, always kept without a bias.
        device: of the returned tensors.
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    log_stride = math.log(stride)
    layout = tokens_per_frame is not None and tokens_per_frame > special and tokens % tokens_per_frame == 0
    if not layout:
        kept = torch.arange(0, tokens, stride, device=device)
        return kept, torch.full((len(kept),), log_stride, device=device)
    P = int(tokens_per_frame)  # type: ignore[arg-type]  # checked by layout
    patches = torch.arange(special, P, stride, device=device)
    within = torch.cat([torch.arange(special, device=device), patches])  # (k,) kept tokens of one frame
    frames = torch.arange(tokens // P, device=device)
    kept = (frames[:, None] * P + within[None]).flatten()  # (K,) = (frames * k,)
    bias = torch.cat([torch.zeros(special, device=device), torch.full((len(patches),), log_stride, device=device)])
    return kept, bias.repeat(len(frames))
