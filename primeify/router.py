"""`HeadRouter`: per-head saliency from q and k without the N x N attention matrix (paper 4.1).

For head h with queries q_i and keys k_j (i, j = 1..N):

    alpha_i = softmax_i( w_h . (tanh(W_h q_i) * sigmoid(U_h q_i)) )   gated attention pooling
    q_pool  = sum_i alpha_i q_i
    r_h     = softmax_j( q_pool . k_j / sqrt(d) )                     one-query attention
    s_h     = max_j r_h(j)                                            saliency

All heads' parameters are stacked so that every head of every sample runs in one batched
computation. Both softmaxes run in float32 whatever the input dtype: saliencies of 1e-2 and
below decide routing and must not drown in bf16 rounding.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["HeadRouter"]


class HeadRouter(nn.Module):
    """Saliency router for all heads of one attention layer.

    Args:
        num_heads: number of attention heads H.
        head_dim: per-head feature size d.
        hidden: size of the gated pooling's hidden layer (paper: 64).
        query: ``"pooled"`` (gated attention pooling) or ``"mean"``: the mean query, an ablation whose
            pooling parameters stay unused.
        device: where to create the parameters.
        dtype: dtype of the parameters.
    """

    trainable_parameter_names = ("gate_tanh", "gate_sigmoid", "gate_out")  # unused under query="mean"

    def __init__(
        self,
        num_heads: int,
        head_dim: int,
        hidden: int = 64,
        query: str = "pooled",
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        self.num_heads, self.head_dim, self.hidden, self.query = num_heads, head_dim, hidden, query
        factory: dict[str, Any] = {"device": device, "dtype": dtype}
        # W_h and U_h as separate stacks: (H, d, hidden) each. Two matmuls give contiguous
        # outputs for tanh and sigmoid, which run much slower on strided halves of one tensor.
        self.gate_tanh = nn.Parameter(torch.empty(num_heads, head_dim, hidden, **factory))
        self.gate_sigmoid = nn.Parameter(torch.empty(num_heads, head_dim, hidden, **factory))
        self.gate_out = nn.Parameter(torch.empty(num_heads, hidden, **factory))  # w_h: (H, hidden)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.normal_(self.gate_tanh, std=self.head_dim**-0.5)
        nn.init.normal_(self.gate_sigmoid, std=self.head_dim**-0.5)
        # w_h = 0 makes alpha uniform at initialisation: the pooled query starts as the mean query,
        # and r_h as the attention of that mean query, a fair saliency estimate before training.
        nn.init.zeros_(self.gate_out)

    def pooling_weights(self, q: Tensor) -> Tensor:
        """alpha: (B, H, N) float32 (or float64) pooling weights over the query tokens of q (B, H, N, d)."""
        q = q.to(self.gate_tanh.dtype)
        if torch.is_grad_enabled():
            gated = torch.tanh(q @ self.gate_tanh) * torch.sigmoid(q @ self.gate_sigmoid)  # (B, H, N, hidden)
        else:  # inference: in place, a third faster on the CPU (no temporaries); autograd needs the others
            gated = (q @ self.gate_tanh).tanh_().mul_((q @ self.gate_sigmoid).sigmoid_())  # (B, H, N, hidden)
        logits = torch.matmul(gated, self.gate_out.unsqueeze(-1)).squeeze(-1)  # (B, H, N)
        return logits.softmax(dim=-1, dtype=_accumulation_dtype(logits))

    def forward(self, q: Tensor, k: Tensor) -> tuple[Tensor, Tensor]:
        """Route from q, k of shape (B, H, N, d).

        Returns:
            r: (B, H, N) float32 (float64 for float64 inputs) routing vector over the keys, each row summing to 1.
            s: (B, H) saliency in r's dtype, the maximum of r.
        """
        if self.query == "mean":
            q_pool = q.mean(dim=-2, keepdim=True)  # (B, H, 1, d)
        else:
            alpha = self.pooling_weights(q)  # (B, H, N)
            q_pool = torch.matmul(alpha.unsqueeze(-2).to(q.dtype), q)  # (B, H, 1, d)
        logits = torch.matmul(q_pool, k.transpose(-1, -2)).squeeze(-2)  # (B, H, N)
        r = (logits.to(_accumulation_dtype(logits)) / math.sqrt(self.head_dim)).softmax(dim=-1)
        return r, r.amax(dim=-1)

    def extra_repr(self) -> str:
        return f"heads={self.num_heads}, head_dim={self.head_dim}, hidden={self.hidden}"


def _accumulation_dtype(t: Tensor) -> torch.dtype:
    return torch.promote_types(t.dtype, torch.float32)
