"""`SurrogateAttention`: the learned linear-cost stand-in for medium-saliency heads (paper 4.3).

For head h with routing vector r_h (from the router) and values V_h:

    C_h     = r_h V_h                               one pooled context vector, (d,)
    z_i     = [v_i, C_h]                            (2d,)
    gamma_i = sigmoid(MLP_gamma(z_i)),  delta_i = MLP_delta(z_i)
    y_i     = C_h + gamma_i * delta_i

Each MLP is Linear(2d, hidden) -> GELU -> Dropout -> Linear(hidden, d). Two facts keep it cheap:
the first layers of both MLPs are one fused matmul, and since z_i = [v_i, C_h], the C_h half of
that matmul is computed once per head instead of once per token.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .chunks import scratch, token_chunks
from .dropout import seeded_dropout

__all__ = ["SurrogateAttention"]


class SurrogateAttention(nn.Module):
    """Surrogate attention for all heads of one layer, run on any subset of (sample, head) pairs.

    Args:
        num_heads: number of attention heads H.
        head_dim: per-head feature size d.
        hidden: hidden size of MLP_gamma and MLP_delta (paper: 64).
        dropout: dropout on the hidden activations while training (paper: 0.1).
        context: ``"routed"``, ``C_h = r_h V_h`` (the method), or ``"mean"``, the mean of V (ablation).
        residual: add the gated correction ``gamma * delta`` (False: ``y_i = C_h`` alone; ablation).
        kind: ``"mlp"`` (the method) or ``"linear"``: parameter-free linear attention with the head's own
            q and k, ``phi(q_i) (phi(K)^T V) / (phi(q_i) . sum_j phi(k_j))`` with ``phi = elu + 1`` (ablation).
        device: where to create the parameters.
        dtype: dtype of the parameters.
    """

    trainable_parameter_names = ("fc1_v", "fc1_c", "fc1_bias", "fc2_gamma", "fc2_delta", "fc2_bias")

    def __init__(
        self,
        num_heads: int,
        head_dim: int,
        hidden: int = 64,
        dropout: float = 0.1,
        context: str = "routed",
        residual: bool = True,
        kind: str = "mlp",
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        self.num_heads, self.head_dim, self.hidden = num_heads, head_dim, hidden
        self.context, self.residual, self.kind = context, residual, kind
        factory: dict[str, Any] = {"device": device, "dtype": dtype}
        # First layers of MLP_gamma and MLP_delta side by side, split by input half [v | C]:
        self.fc1_v = nn.Parameter(torch.empty(num_heads, head_dim, 2 * hidden, **factory))  # (H, d, 2h)
        self.fc1_c = nn.Parameter(torch.empty(num_heads, head_dim, 2 * hidden, **factory))  # (H, d, 2h)
        self.fc1_bias = nn.Parameter(torch.empty(num_heads, 2 * hidden, **factory))  # (H, 2h)
        self.fc2_gamma = nn.Parameter(torch.empty(num_heads, hidden, head_dim, **factory))  # (H, h, d)
        self.fc2_delta = nn.Parameter(torch.empty(num_heads, hidden, head_dim, **factory))  # (H, h, d)
        self.fc2_bias = nn.Parameter(torch.empty(num_heads, 2, head_dim, **factory))  # (H, [gamma, delta], d)
        self.dropout = nn.Dropout(dropout)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        fan_in = (2 * self.head_dim) ** -0.5
        nn.init.uniform_(self.fc1_v, -fan_in, fan_in)
        nn.init.uniform_(self.fc1_c, -fan_in, fan_in)
        nn.init.zeros_(self.fc1_bias)
        nn.init.normal_(self.fc2_gamma, std=self.hidden**-0.5)
        # delta starts at zero, so an untrained surrogate outputs C_h: routed one-query attention.
        nn.init.zeros_(self.fc2_delta)
        nn.init.zeros_(self.fc2_bias)

    @property
    def learns(self) -> bool:
        """Whether its parameters shape the output (not for the linear-attention and no-residual ablations)."""
        return self.kind == "mlp" and self.residual

    @property
    def needs_qk(self) -> bool:
        """Whether `forward` needs the pairs' queries and keys (the linear-attention ablation)."""
        return self.kind == "linear"

    def forward(self, v: Tensor, r: Tensor, heads: Tensor, q: Tensor | None = None, k: Tensor | None = None, *,
                seeds: Sequence[int] | None = None, at: Tensor | None = None) -> Tensor:
        """Surrogate outputs for P (sample, head) pairs.

        Args:
            v: (P, N, d) values of the pairs.
            r: (P, N) routing vectors of the pairs.
            heads: (P,) head index of each pair, selecting its parameters.
            q, k: (P, N, d) queries and keys of the pairs; only the linear-attention kind reads them.
            seeds: one dropout seed per pair: while training, pair i's dropout mask is drawn from ``seeds[i]``
                alone, whatever else is in the batch; None draws it from the global RNG (``nn.Dropout``).
            at: (R,) the tokens whose outputs are wanted (the context still pools all N); None: every token.

        Returns:
            (P, N, d) surrogate outputs (P, R, d with ``at``), in v's dtype.
        """
        if self.kind == "linear":  # q and k are given for this kind (needs_qk)
            return _linear_attention(cast(Tensor, q) if at is None else cast(Tensor, q)[:, at], cast(Tensor, k), v)
        out_dtype, dtype = v.dtype, self.fc1_v.dtype
        v = v.to(dtype)
        if self.context == "mean":
            context = v.mean(dim=1, keepdim=True)  # (P, 1, d)
        else:
            context = torch.matmul(r.to(dtype).unsqueeze(-2), v)  # C_h: (P, 1, d)
        tokens = v if at is None else v[:, at]  # (P, N or R, d)
        if not self.residual:
            return context.expand_as(tokens).to(out_dtype)
        # The C_h half of the first layer, once per pair: (P, 1, 2h)
        per_head = torch.baddbmm(self.fc1_bias[heads].unsqueeze(1), context, self.fc1_c[heads])
        hidden = torch.baddbmm(per_head, tokens, self.fc1_v[heads])  # (P, N or R, 2h)
        hidden = F.gelu(hidden)
        if self.training and seeds is not None:
            hidden = seeded_dropout(hidden, self.dropout.p, seeds)
        else:
            hidden = self.dropout(hidden)
        gamma_hidden, delta_hidden = hidden.split(self.hidden, dim=-1)  # (P, N, h) each
        bias = self.fc2_bias[heads]  # (P, 2, d)
        gamma = torch.baddbmm(bias[:, 0:1], gamma_hidden, self.fc2_gamma[heads])  # (P, N, d)
        gamma = torch.sigmoid(gamma) if torch.is_grad_enabled() else gamma.sigmoid_()  # in place when inferring
        delta = torch.baddbmm(bias[:, 1:2], delta_hidden, self.fc2_delta[heads])  # (P, N, d)
        return torch.addcmul(context, gamma, delta).to(out_dtype)  # (P, N, d)

    def can_write_pairs(self, v: Tensor) -> bool:
        """Whether `write_pairs` computes this surrogate for values like ``v``: the MLP kind (its ablations
        included) at inference (no autograd, no dropout), with v in the parameters' dtype (`forward` would convert it)."""
        return self.kind == "mlp" and not self.training and not torch.is_grad_enabled() and v.dtype == self.fc1_v.dtype

    def write_pairs(self, out: Tensor, v: Tensor, r: Tensor, pairs: list[tuple[int, int]]) -> None:
        """`forward` of a layer's (sample, head) ``pairs`` at inference, written into the layer's merged output.

        The values of ``forward(v[pairs], r[pairs], heads)`` (where `can_write_pairs`), without its whole-sequence
        intermediates: the pairs' values are never gathered whole, and on the CPU the MLP runs token chunk by
        token chunk (`token_chunks`) through buffers that stay in cache, each chunk's outputs written straight
        into ``out``.

        Args:
            out: (B, N, H, d) the layer's merged head outputs; the pairs' slots ``out[b, :, h]`` are written.
            v: (B, H, N, d) values of all heads (any strides, e.g. views into the fused qkv output).
            r: (B, H, N) routing vectors of all heads.
            pairs: (sample, head) of each pair.
        """
        N, d = v.shape[2:]
        heads = torch.tensor([h for _, h in pairs], device=v.device)  # (P,) head of each pair
        if self.context == "mean":
            context = torch.stack([v[b, h].mean(dim=0, keepdim=True) for b, h in pairs])  # (P, 1, d)
        else:  # C_h = r_h V_h, each from the strided view: no gathered copy of V
            context = torch.stack([r[b, h, None].to(v.dtype) @ v[b, h] for b, h in pairs])  # (P, 1, d)
        if not self.residual:
            for (b, h), c in zip(pairs, context):
                out[b, :, h] = c  # (1, d) broadcast over N
            return
        P, h2 = len(pairs), 2 * self.hidden
        per_head = torch.baddbmm(self.fc1_bias[heads].unsqueeze(1), context, self.fc1_c[heads])  # (P, 1, 2h)
        fc1_v, fc2_gamma, fc2_delta = self.fc1_v[heads], self.fc2_gamma[heads], self.fc2_delta[heads]
        bias = self.fc2_bias[heads]  # (P, 2, d)
        chunks = token_chunks(N, P * h2 * v.element_size(), v.device)
        longest = chunks[0].stop - chunks[0].start
        buffers = [v.new_empty(P * longest * width) for width in (d, h2, d)]
        for chunk in chunks:
            n = chunk.stop - chunk.start
            values, hidden, delta = (scratch(b, P, n, width) for b, width in zip(buffers, (d, h2, d)))
            torch.stack([v[b, h, chunk] for b, h in pairs], out=values)  # (P, n, d): strided views, copied once
            torch.ops.aten.gelu_(torch.baddbmm(per_head, values, fc1_v, out=hidden))  # (P, n, 2h), in place
            gamma_hidden, delta_hidden = hidden.split(self.hidden, dim=-1)  # (P, n, h) each
            gamma = torch.baddbmm(bias[:, 0:1], gamma_hidden, fc2_gamma, out=values).sigmoid_()  # (P, n, d): v is spent
            torch.baddbmm(bias[:, 1:2], delta_hidden, fc2_delta, out=delta)  # (P, n, d)
            for i, (b, h) in enumerate(pairs):
                torch.addcmul(context[i], gamma[i], delta[i], out=out[b, chunk, h])  # (n, d)

    def extra_repr(self) -> str:
        return f"heads={self.num_heads}, head_dim={self.head_dim}, hidden={self.hidden}"


def _linear_attention(q: Tensor, k: Tensor, v: Tensor) -> Tensor:
    """Kernelised attention of (P, N, d) q, k, v with phi = elu + 1, in O(N d^2), float32 accumulation."""
    acc = torch.promote_types(v.dtype, torch.float32)
    phi_q, phi_k = F.elu(q.to(acc)) + 1, F.elu(k.to(acc)) + 1  # (P, N, d), positive
    kv = phi_k.transpose(-1, -2) @ v.to(acc)  # (P, d, d)
    norm = phi_q @ phi_k.sum(dim=1, keepdim=True).transpose(-1, -2)  # (P, N, 1)
    return (phi_q @ kv / norm).to(v.dtype)
