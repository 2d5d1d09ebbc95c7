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
        ``heads``: q holds only these heads (a static plan's surrogate heads), in this order. The differentiable
        form, which `forward` uses under autograd; inference pools without it (`_inference_pool`)."""
        w_tanh, w_sigmoid, w_out = self._gates(heads)
        q = q.to(w_tanh.dtype)
        gated = torch.tanh(q @ w_tanh) * torch.sigmoid(q @ w_sigmoid)  # (B, H, N, hidden)
        logits = torch.matmul(gated, w_out.unsqueeze(-1)).squeeze(-1)  # (B, H, N)
        return logits.softmax(dim=-1, dtype=_accumulation_dtype(logits))

    def _gates(self, heads: list[int] | None) -> tuple[Tensor, Tensor, Tensor]:
        """W (H, d, h), U (H, d, h) and w (H, h) of ``heads`` (all heads for None)."""
        if heads is None:
            return self.gate_tanh, self.gate_sigmoid, self.gate_out
        return self.gate_tanh[heads], self.gate_sigmoid[heads], self.gate_out[heads]

    def forward(self, q: Tensor, k: Tensor, heads: list[int] | None = None) -> tuple[Tensor, Tensor]:
        """Route from q, k of shape (B, H, N, d) (``heads``: of only these heads, in this order).

        Returns:
            r: (B, H, N) float32 (float64 for float64 inputs) routing vector over the keys, each row summing to 1.
            s: (B, H) saliency in r's dtype, the maximum of r.
        """
        if self.query == "mean":
            q_pool = q.mean(dim=-2, keepdim=True)  # (B, H, 1, d)
        elif torch.is_grad_enabled():
            alpha = self.pooling_weights(q, heads)  # (B, H, N)
            q_pool = torch.matmul(alpha.unsqueeze(-2).to(q.dtype), q)  # (B, H, 1, d)
        else:  # inference: in place, in token chunks, one pass over q; autograd needs the whole temporaries
            q_pool = _inference_pool(q, *self._gates(heads))  # (B, H, 1, d)
        logits = torch.matmul(q_pool, k.transpose(-1, -2)).squeeze(-2)  # (B, H, N)
        r = (logits.to(_accumulation_dtype(logits)) / math.sqrt(self.head_dim)).softmax(dim=-1)
        return r, r.amax(dim=-1)

    def extra_repr(self) -> str:
        return f"heads={self.num_heads}, head_dim={self.head_dim}, hidden={self.hidden}"


def _inference_pool(q: Tensor, w_tanh: Tensor, w_sigmoid: Tensor, w_out: Tensor) -> Tensor:
    """The pooled query sum_i alpha_i q_i, (B, H, 1, d) in q's dtype, without autograd and in one pass over q.

    Both gates come from one matmul and one in-place tanh: sigmoid(u) = (1 + tanh(u / 2)) / 2, so U is halved
    and t (1 + tanh(U q / 2)) meets w / 2. On the CPU the tokens go chunk by chunk through one buffer
    (`token_chunks`), so the (B, H, N, 2h) gates never exist at once, and the softmax over the tokens runs
    online (a running maximum rescales the partial sums), so each chunk of q is pooled while in cache. In
    bfloat16 or float16 only the gates' matmul runs in that dtype: the tanh, the gating product and the two
    thin matmuls (one output row each) run in float32, where the CPU computes them about three times faster.

    Args:
        q: (B, H, N, d) queries.
        w_tanh, w_sigmoid: (H, d, h) W and U of q's heads.
        w_out: (H, h) w of q's heads.
    """
    B, H, N, d = q.shape
    h, dtype, acc = w_out.shape[-1], w_out.dtype, _accumulation_dtype(q)
    gates = torch.cat([w_tanh, w_sigmoid * 0.5], dim=-1).transpose(-1, -2)  # (H, 2h, d): tokens along the columns
    out = (w_out * 0.5).unsqueeze(-2).to(acc)  # (H, 1, h)
    chunks = token_chunks(N, B * H * 2 * h * acc.itemsize, q.device)
    longest = B * H * 2 * h * (chunks[0].stop - chunks[0].start)
    buffer = q.new_empty(longest, dtype=dtype)
    widened = q.new_empty(longest, dtype=acc) if dtype != acc else buffer  # the gates in acc's dtype
    peak = q.new_full((B, H, 1), float("-inf"), dtype=acc)  # running maximum of the logits
    total = q.new_zeros(B, H, 1, dtype=acc)  # sum of exp(logit - peak)
    pooled = q.new_zeros(B, H, 1, d, dtype=acc)  # sum of exp(logit - peak) q_i
    for chunk in chunks:
        n = chunk.stop - chunk.start
        q_chunk = q[:, :, chunk]  # (B, H, n, d)
        a = torch.matmul(gates, q_chunk.to(dtype).transpose(-1, -2), out=scratch(buffer, B, H, 2 * h, n))  # (B, H, 2h, n)
        if widened is not buffer:
            a = scratch(widened, B, H, 2 * h, n).copy_(a)
        t, u = a.tanh_().split(h, dim=-2)  # (B, H, h, n) each
        logits = torch.matmul(out, t.addcmul_(t, u)).squeeze(-2)  # (B, H, n): t (1 + u) = 2 tanh(Wq) sigmoid(Uq)
        new_peak = torch.maximum(peak, logits.amax(dim=-1, keepdim=True))
        rescale = (peak - new_peak).exp()  # (B, H, 1); 0 before the first chunk
        weights = (logits - new_peak).exp()  # (B, H, n)
        total = total * rescale + weights.sum(dim=-1, keepdim=True)
        pooled = pooled * rescale.unsqueeze(-1) + torch.matmul(weights.unsqueeze(-2), q_chunk.to(acc))
        peak = new_peak
    return (pooled / total.unsqueeze(-1)).to(q.dtype)


def _accumulation_dtype(t: Tensor) -> torch.dtype:
    return torch.promote_types(t.dtype, torch.float32)
