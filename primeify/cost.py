"""Routing cost: a global layer's attention FLOPs under a mode mix, as a fraction of exact attention's.

Counted per head of N tokens and size d (multiply-adds count two):

- exact: ``4 N^2 d`` (q k^T and the weights times V);
- strided: ``4 N K d`` over the K kept keys, about ``N / key_stride`` (`primeify.strided`);
- mean pooling: ``N d``;
- surrogate: its context ``r V`` (``2 N d``) and its per-token MLPs over ``[v_i, C]`` (``8 N d h``, hidden h),
  plus the router that gives it ``r``;
- the router, wherever a decision or a surrogate needs it: gated pooling (``4 N d h_r``, hidden h_r), its logits
  and pooling (``2 N h_r + 2 N d``) and the one-query attention (``2 N d`` and the softmax);
- the probe of the measured criterion (`primeify.probe`): R exact rows over all keys (``4 R N d``), beside the
  router every head runs for the surrogate's context.

Routing overhead is included: a ``routed`` policy runs the router on every head to decide, the ``probe`` policy
the router and the probe rows on every head, a static plan or a random draw the router only on its surrogate
heads. The q/k/v and output projections are the same in every mode and left out.
"""

from __future__ import annotations

__all__ = ["routing_cost", "DECISIONS"]

DECISIONS = ("router", "probe", "none")  # what decides the modes at run time: the router, the probe rows, nothing


def _router(tokens: int, d: int, hidden: int) -> float:
    return 4 * tokens * d * hidden + 2 * tokens * hidden + 4 * tokens * d


def routing_cost(mix: dict[str, float], tokens: int, head_dim: int, *, router_hidden: int = 64,
                 surrogate_hidden: int = 64, decision: str = "router", probe_rows: int = 64,
                 key_stride: int = 4) -> float:
    """Attention FLOPs of a mix (shares of heads per mode, summing to 1) over exact attention's, overhead included.

    Args:
        mix: shares of heads per mode (``mean``, ``surrogate``, ``strided``, ``exact``; a missing mode has none).
        tokens: N, the layer's sequence length.
        head_dim: d.
        router_hidden: the router's gated-pooling hidden size.
        surrogate_hidden: the surrogate MLPs' hidden size.
        decision: ``"router"`` (the routed policy: every head's router runs), ``"probe"`` (the measured criterion:
            the router and ``probe_rows`` exact rows on every head) or ``"none"`` (a static plan or a fixed draw: the
            router only for surrogate heads).
        probe_rows: R, the probe rows per head of the ``probe`` decision.
        key_stride: the strided mode's stride.
    """
    if decision not in DECISIONS:
        raise ValueError(f"decision must be one of {DECISIONS}, got {decision!r}")
    n, d = float(tokens), float(head_dim)
    exact = 4 * n * n * d
    router = _router(tokens, head_dim, router_hidden)
    surrogate = 2 * n * d + 8 * n * d * surrogate_hidden + (router if decision == "none" else 0.0)
    per_head = (mix.get("exact", 0.0) * exact + mix.get("strided", 0.0) * exact / key_stride
                + mix.get("surrogate", 0.0) * surrogate + mix.get("mean", 0.0) * n * d)
    if decision in ("router", "probe"):
        per_head += router
    if decision == "probe":
        per_head += 4 * probe_rows * n * d
    return per_head / exact
