"""`FloorAttention`: the work no routed layer can avoid, as a drop-in for a benchmark's third variant.

A Prime layer must compute q, k and v for every head (the router reads every head's q and k, after
the layer's own q/k norm and RoPE), exact attention for its exact heads, and the output projection.
The floor is exactly that and nothing else: no router, no surrogate, no mean pooling, no gathers;
the other heads' outputs are zeros. A model whose Prime layers are swapped for their floors runs at
the most any Prime layer could give for that mix, the Amdahl limit of the mix on this model.
"""

from __future__ import annotations

from typing import Any

import torch.nn.functional as F
from torch import Tensor, nn

from ..layers.attention import PrimeAttention
from ..layers.modes import EXACT

__all__ = ["FloorAttention", "exact_heads"]


def exact_heads(layer: PrimeAttention) -> int:
    """Exact heads of ``layer``'s last forward (most over its samples); all of them before any forward."""
    modes = layer.last_modes
    return layer.num_heads if modes is None else int((modes == EXACT).sum(dim=-1).max())


class FloorAttention(nn.Module):
    """q/k/v of all heads (the layer's spec: norms and RoPE included), SDPA on the first ``exact`` heads only,
    the output projection; outputs of the other heads are zeros (the timing is what counts).

    Args:
        layer: the Prime layer whose original module and spec it runs.
        exact: how many heads run exact attention.
    """

    def __init__(self, layer: PrimeAttention, exact: int) -> None:
        super().__init__()
        if not 0 <= exact <= layer.num_heads:
            raise ValueError(f"exact heads must be in [0, {layer.num_heads}], got {exact}")
        self.base, self.spec, self.exact = layer.base, layer.spec, exact

    def forward(self, *args: Any, **kwargs: Any) -> Tensor:
        x, call = self.spec.bind(args, kwargs)
        B, N, C = x.shape
        q, k, v = self.spec.qkv(self.base, x, call)  # (B, H, N, d) each
        y = v.new_zeros(B, N, v.shape[1], v.shape[3])  # (B, N, H, d)
        if self.exact:
            # Contiguous first, as Prime's exact path gathers them: on the CPU the flash kernel runs a third slower
            # on strided views into the fused qkv output, which would inflate the floor.
            q, k, v = (t[:, : self.exact].contiguous() for t in (q, k, v))  # (B, E, N, d) each
            out = F.scaled_dot_product_attention(q, k, v, scale=self.spec.scale(self.base))
            y[:, :, : self.exact] = out.transpose(1, 2)  # (B, N, E, d)
        return self.spec.project(self.base, y.reshape(B, N, C))

    def extra_repr(self) -> str:
        return f"exact={self.exact}"
