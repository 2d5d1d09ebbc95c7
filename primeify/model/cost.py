"""Routing cost: a global layer's attention FLOPs under a mode mix, as a fraction of exact attention's.

Counted per head of N tokens and size d (multiply-adds count two):

- exact: ``4 N^2 d`` (q k^T and the weights times V);
- strided: ``4 N K d`` over the K kept keys (`primeify.layers.strided`: each frame's special tokens and every
  ``key_stride``-th patch token, so K is about ``N / key_stride`` only where frames are long);
- mean pooling: ``N d``;
- surrogate: its context ``r V`` (``2 N d``) and its per-token MLPs over ``[v_i, C]`` (``8 N d h``, hidden h),
  plus the router that gives it ``r``;
- the router, wherever a decision or a surrogate needs it: gated pooling (``4 N d h_r``, hidden h_r), its logits
  and pooling (``2 N h_r + 2 N d``) and the one-query attention (``2 N d`` and the softmax);
- the probe of the measured criterion (`primeify.layers.probe`): R exact rows over all keys (``4 R N d``), and the router
  on every head only where the surrogate is among its modes (its context).

Routing overhead is included: the saliency criterion runs the router on every head to decide, the probe its rows
on every head (and the router where the surrogate may be chosen), a static plan or a random draw the router only
on its surrogate heads. The q/k/v and output projections are the same in every mode and left out.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from ..layers.attention import PrimeAttention

__all__ = ["routing_cost", "layer_cost", "DECISIONS"]

DECISIONS = ("router", "probe", "none")  # what decides the modes at run time: the router, the probe rows, nothing


def _router(tokens: int, d: int, hidden: int) -> float:
    return 4 * tokens * d * hidden + 2 * tokens * hidden + 4 * tokens * d


def routing_cost(mix: dict[str, float], tokens: int, head_dim: int, *, router_hidden: int = 64,
                 surrogate_hidden: int = 64, decision: str = "router", probe_rows: int = 16,
                 probe_router: bool = False, kept_keys: int | None = None) -> float:
    """Attention FLOPs of a mix (shares of heads per mode, summing to 1) over exact attention's, overhead included.

    Args:
        mix: shares of heads per mode (``mean``, ``surrogate``, ``strided``, ``exact``; a missing mode has none).
        tokens: N, the layer's sequence length.
        head_dim: d.
        router_hidden: the router's gated-pooling hidden size.
        surrogate_hidden: the surrogate MLPs' hidden size.
        decision: ``"router"`` (the saliency criterion: every head's router runs), ``"probe"`` (the measured
            criterion: ``probe_rows`` exact rows on every head) or ``"none"`` (a static plan or a fixed draw: the
            router only for surrogate heads).
        probe_rows: R, the probe rows per head of the ``probe`` decision.
        probe_router: the ``probe`` decision also runs every head's router (the surrogate is among its modes).
        kept_keys: K, the strided mode's keys (`primeify.layers.strided.strided_keys`); None: N / 4.
    """
    if decision not in DECISIONS:
        raise ValueError(f"decision must be one of {DECISIONS}, got {decision!r}")
    n, d = float(tokens), float(head_dim)
    exact = 4 * n * n * d
    router = _router(tokens, head_dim, router_hidden)
    everywhere = decision == "router" or (decision == "probe" and probe_router)  # every head's router runs
    surrogate = 2 * n * d + 8 * n * d * surrogate_hidden + (0.0 if everywhere else router)
    kept = n / 4 if kept_keys is None else float(kept_keys)
    per_head = (mix.get("exact", 0.0) * exact + mix.get("strided", 0.0) * 4 * n * kept * d
                + mix.get("surrogate", 0.0) * surrogate + mix.get("mean", 0.0) * n * d)
    if everywhere:
        per_head += router
    if decision == "probe":
        per_head += 4 * probe_rows * n * d
    return per_head / exact


def layer_cost(layer: PrimeAttention, mix: dict[str, float], tokens: int, decision: str) -> float:
    """`routing_cost` of a mix on ``layer`` at ``tokens`` tokens, with its build config's sizes and probe, and the
    strided mode's keys of its last forward's frame layout.

    Args:
        decision: ``"router"``, ``"probe"``, ``"none"`` (`DECISIONS`), or ``"routed"``: the layer's own criterion.
    """
    config = layer.config
    if decision == "routed":
        decision = "probe" if config.criterion == "probe" else "router"
    return routing_cost(mix, tokens, layer.router.head_dim, router_hidden=config.router_hidden,
                        surrogate_hidden=config.surrogate_hidden, decision=decision, probe_rows=config.probe_rows,
                        probe_router="surrogate" in config.probe_modes.split("+"),
                        kept_keys=len(layer.strided_keys(tokens, torch.device("cpu"))[0]))
