"""Routing cost against the FLOPs torch counts on the real modules (torch.utils.flop_counter)."""

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from primeify.layers.router import HeadRouter
from primeify.layers.surrogate import SurrogateAttention
from primeify.model.cost import routing_cost

N, D, HIDDEN = 96, 16, 8


def flops(fn) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def test_each_mode_costs_what_torch_counts_for_its_modules():
    q, k, v = (torch.randn(1, 1, N, D) for _ in range(3))
    router = HeadRouter(1, D, HIDDEN)
    surrogate = SurrogateAttention(1, D, HIDDEN, dropout=0.0).eval()
    exact = flops(lambda: (q @ k.transpose(-1, -2)).softmax(-1) @ v)  # what SDPA computes
    routed = flops(lambda: router(q, k))  # the differentiable path: every matmul of the router's formula
    r = router(q, k)[0]
    mlp = flops(lambda: surrogate(v[0], r[0], torch.tensor([0])))  # context r V and the per-token MLPs
    kwargs = {"router_hidden": HIDDEN, "surrogate_hidden": HIDDEN}
    assert routing_cost({"exact": 1.0}, N, D, decision="none", **kwargs) == pytest.approx(1.0)
    assert exact == pytest.approx(4 * N * N * D, rel=0.01)
    router_share = routing_cost({"mean": 1.0}, N, D, decision="router", **kwargs) - routing_cost(
        {"mean": 1.0}, N, D, decision="none", **kwargs)
    assert router_share * exact == pytest.approx(routed, rel=0.05)
    surrogate_share = routing_cost({"surrogate": 1.0}, N, D, decision="none", **kwargs)
    assert surrogate_share * exact == pytest.approx(routed + mlp, rel=0.05)  # its router runs for its context


def test_a_mix_costs_its_shares_and_an_unknown_decision_is_refused():
    mix = {"mean": 0.5, "surrogate": 0.4, "exact": 0.1}
    parts = {m: routing_cost({m: 1.0}, 560, 32, decision="none") for m in mix}
    assert routing_cost(mix, 560, 32, decision="none") == pytest.approx(sum(mix[m] * parts[m] for m in mix))
    assert routing_cost({"exact": 1.0}, 560, 32, decision="router") > 1.0  # deciding costs something
    with pytest.raises(ValueError, match="decision"):
        routing_cost(mix, 560, 32, decision="oracle")
