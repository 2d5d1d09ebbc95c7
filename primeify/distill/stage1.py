"""Stage 1, layer-local: each layer's routers and surrogates learn from that very layer's exact attention.

The layer's exact output flows on, so every layer sees the teacher's own hidden states; beside it,
every head's router and surrogate run on the layer's q, k, v, and their losses against the exact
attention are kept on the policy (one `Stage1Policy` per layer), not on the layer:

- router: ``KL(p_bar || r_bar) + peak_weight * |max p - max r|`` with ``p = max_q A``;
- surrogate: ``||Delta_hat - Delta|| + cos_weight * (1 - cos)`` with ``Delta = (A - I) V``, on the
  router's current routing, detached (each loss trains one module).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from torch import Tensor

from ..layers.attention import every_pair
from ..layers.policy import LayerPolicy
from .losses import latent_loss, router_loss
from .targets import attention_targets

__all__ = ["Stage1Policy"]


@dataclass
class Stage1Policy(LayerPolicy):
    """Stage-1 distillation of one layer; ``peak_weight`` and ``cos_weight`` are the losses' lambdas.

    ``losses`` holds the ``router`` and ``latent`` losses of the layer's last forward.
    """

    peak_weight: float = 1.0
    cos_weight: float = 1.0
    losses: dict[str, Tensor] = field(default_factory=dict, repr=False)
    name: ClassVar[str] = "stage1"

    def forward_layer(self, layer: Any, q: Tensor, k: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        """The exact attention (B, H, N, d) and the routers' saliencies (B, H); keeps both losses."""
        B, H, N, d = v.shape
        targets = attention_targets(q, k, v, scale=layer.spec.scale(layer.base))
        r, s = layer.router(q, k)  # (B, H, N), (B, H)
        heads = torch.arange(H, device=v.device).repeat(B)
        qk = (q.reshape(B * H, N, d), k.reshape(B * H, N, d)) if layer.surrogate.needs_qk else ()
        seeds = layer.pair_seeds(*every_pair(B, H))
        y_hat = layer.surrogate(v.reshape(B * H, N, d), r.detach().reshape(B * H, N), heads, *qk,
                                seeds=seeds).view(B, H, N, d)
        self.losses = {"router": router_loss(r, targets.p, self.peak_weight),
                       "latent": latent_loss(y_hat - v, targets.delta(v), self.cos_weight)}
        return targets.out, s
