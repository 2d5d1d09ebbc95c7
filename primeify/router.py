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

from .chunks import scratch, token_chunks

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

    def pooling_weights(self, q: Tensor, heads: list[int] | None = None) -> Tensor:
        """alpha: (B, H, N) float32 (or float64) pooling weights over the query tokens of q (B, H, N, d);
        ``heads``: q holds only these heads (a static plan's surrogate heads), in this order."""
        w_tanh: Tensor = self.gate_tanh
        w_sigmoid: Tensor = self.gate_sigmoid
        w_out: Tensor = self.gate_out
        if heads is not None:
            w_tanh, w_sigmoid, w_out = w_tanh[heads], w_sigmoid[heads], w_out[heads]
        q = q.to(w_tanh.dtype)
        if torch.is_grad_enabled():
            gated = torch.tanh(q @ w_tanh) * torch.sigmoid(q @ w_sigmoid)  # (B, H, N, hidden)
            logits = torch.matmul(gated, w_out.unsqueeze(-1)).squeeze(-1)  # (B, H, N)
        else:  # inference: in place and in token chunks; autograd needs the whole temporaries
            logits = _inference_logits(q, w_tanh, w_sigmoid, w_out)
        return logits.softmax(dim=-1, dtype=_accumulation_dtype(logits))

    def forward(self, q: Tensor, k: Tensor, heads: list[int] | None = None) -> tuple[Tensor, Tensor]:
        """Route from q, k of shape (B, H, N, d) (``heads``: of only these heads, in this order).

        Returns:
            r: (B, H, N) float32 (float64 for float64 inputs) routing vector over the keys, each row summing to 1.
            s: (B, H) saliency in r's dtype, the maximum of r.
        """
        if self.query == "mean":
            q_pool = q.mean(dim=-2, keepdim=True)  # (B, H, 1, d)
        else:
            alpha = self.pooling_weights(q, heads)  # (B, H, N)
            q_pool = torch.matmul(alpha.unsqueeze(-2).to(q.dtype), q)  # (B, H, 1, d)
        logits = torch.matmul(q_pool, k.transpose(-1, -2)).squeeze(-2)  # (B, H, N)
        r = (logits.to(_accumulation_dtype(logits)) / math.sqrt(self.head_dim)).softmax(dim=-1)
        return r, r.amax(dim=-1)

    def extra_repr(self) -> str:
        return f"heads={self.num_heads}, head_dim={self.head_dim}, hidden={self.hidden}"


def _inference_logits(q: Tensor, w_tanh: Tensor, w_sigmoid: Tensor, w_out: Tensor) -> Tensor:
    """The gating logits w . (tanh(W q_i) * sigmoid(U q_i)), (B, H, N), without autograd.

    Both gates come from one matmul and one in-place tanh: sigmoid(u) = (1 + tanh(u / 2)) / 2, so U is
    halved and t (1 + tanh(U q / 2)) meets w / 2. On the CPU the tokens go chunk by chunk through one
    buffer (`token_chunks`), so the (B, H, N, 2h) gates never exist at once.

    Args:
        q: (B, H, N, d) queries in the parameters' dtype.
        w_tanh, w_sigmoid: (H, d, h) W and U of q's heads.
        w_out: (H, h) w of q's heads.
    """
    B, H, N, _ = q.shape
    h = w_out.shape[-1]
    gates = torch.cat([w_tanh, w_sigmoid * 0.5], dim=-1)  # (H, d, 2h)
    out = (w_out * 0.5).unsqueeze(-1)  # (H, h, 1)
    chunks = token_chunks(N, B * H * 2 * h * q.element_size(), q.device)
    buffer = q.new_empty(B * H * (chunks[0].stop - chunks[0].start) * 2 * h)
    logits = []
    for chunk in chunks:
        a = scratch(buffer, B, H, chunk.stop - chunk.start, 2 * h)  # (B, H, n, 2h)
        t, u = torch.matmul(q[:, :, chunk], gates, out=a).tanh_().split(h, dim=-1)  # (B, H, n, h) each
        logits.append(torch.matmul(t.addcmul_(t, u), out).squeeze(-1))  # t (1 + u) = 2 tanh(Wq) sigmoid(Uq)
    return torch.cat(logits, dim=-1)  # (B, H, N)


def _accumulation_dtype(t: Tensor) -> torch.dtype:
    return torch.promote_types(t.dtype, torch.float32)
