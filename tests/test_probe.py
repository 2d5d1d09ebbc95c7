"""Probe rows: the estimated errors of the cheap modes, against a float64 computation written per row; the probe
policy and its calibrated budget."""

import math

import pytest
import torch
from torch.testing import assert_close

from primeify.layers.probe import exact_rows, probe_indices, projected_error


def test_probe_rows_spread_over_the_sequence_and_take_every_token_when_few():
    assert probe_indices(100, 5).tolist() == [0, 25, 50, 74, 99]
    assert probe_indices(4, 64).tolist() == [0, 1, 2, 3]


@torch.no_grad()
def test_a_layer_s_probe_errors_match_a_per_row_float64_reference():
    from helpers import randomize_, ref_qkv, ref_surrogate_head

    from primeify import AttentionSpec, PrimeAttention
    from primeify.layers.reference import ReferenceAttention, grid_positions
    from primeify.layers.strided import strided_keys

    torch.manual_seed(0)
    base = ReferenceAttention(32, 4, qk_norm=True, rope=True).double().eval()
    layer = PrimeAttention(base, AttentionSpec()).double().eval()
    randomize_(layer.surrogate, 1)
    layer.frame_layout = (12, 2)
    x, pos = torch.randn(2, 24, 32, dtype=torch.float64), grid_positions(2, 2, 3, 4)
    q, k, v = ref_qkv(base, x, pos)
    r = layer.router(q, k)[0]
    got = layer.probe_errors(q, k, v, r, rows=10)  # (B, H, 3): mean, surrogate, strided
    index, (kept, bias) = probe_indices(24, 10), strided_keys(24, 4, 12, 2)
    scale, w = base.head_dim ** -0.5, base.proj.weight.double()
    for b in range(2):
        outputs, estimates = [], {"mean": [], "surrogate": [], "strided": []}
        for h in range(4):
            wh = w[:, h * 8:(h + 1) * 8]
            surrogate = ref_surrogate_head(v[b, h], r[b, h].double(), layer.surrogate, h)
            rows = {"exact": [], "mean": [], "surrogate": [], "strided": []}
            for i in index.tolist():
                rows["exact"].append(torch.softmax(q[b, h, i] @ k[b, h].T * scale, 0) @ v[b, h] @ wh.T)
                rows["mean"].append(v[b, h].mean(0) @ wh.T)
                rows["surrogate"].append(surrogate[i] @ wh.T)
                rows["strided"].append(torch.softmax(q[b, h, i] @ k[b, h, kept].T * scale + bias.double(), 0)
                                       @ v[b, h, kept] @ wh.T)
            outputs.append(torch.stack(rows["exact"]))
            for mode in estimates:
                estimates[mode].append(float((outputs[-1] - torch.stack(rows[mode])).square().sum()))
        energy = float(sum(o.square().sum() for o in outputs))  # the layer's, all heads
        for m, mode in enumerate(("mean", "surrogate", "strided")):
            for h in range(4):
                assert math.isclose(float(got[b, h, m]), estimates[mode][h] / energy, rel_tol=1e-4), (b, h, mode)


def test_a_head_that_attends_uniformly_costs_nothing_on_mean_pooling():
    q = torch.zeros(1, 1, 16, 4)  # every logit 0: uniform attention, exactly the mean of V
    v = torch.randn(1, 1, 16, 4)
    _, _, exact = exact_rows(q, torch.randn(1, 1, 16, 4), v, 0.5, rows=8)
    error = projected_error(exact, v.mean(dim=2, keepdim=True).expand_as(exact), torch.randn(6, 4))
    assert_close(error, torch.zeros(1, 1), atol=1e-10, rtol=0)


def _wrapped():
    from helpers import GLOBAL_TARGETS, TinyAlternating

    import primeify

    torch.manual_seed(0)
    return primeify.wrap(TinyAlternating().eval(), "generic", config={"targets": GLOBAL_TARGETS})


def test_the_probe_policy_routes_by_estimated_error_and_observes_without_changing_the_output():
    import primeify
    from primeify.layers.modes import EXACT, MEAN

    model, x = _wrapped(), torch.randn(2, 2, 9, 32)
    layers = primeify.prime_layers(model).values()
    with torch.no_grad():
        exact = model(x)
        primeify.set_policy(model, "probe", observe=True)
        assert torch.equal(model(x), exact)
        errors = [layer.last_probe_errors for layer in layers]
        assert all(e.shape == (2, layer.num_heads, 3) and (e >= 0).all() for e, layer in zip(errors, layers))
        primeify.set_policy(model, "probe", budget=float("inf"))
        model(x)
        assert all((layer.last_modes == MEAN).all() for layer in layers)
        primeify.set_policy(model, "probe", budget=0.0)
        assert_close(model(x), exact, rtol=1e-5, atol=1e-5)  # nothing is free: every head exact
        assert all((layer.last_modes == EXACT).all() for layer in layers)


def test_a_calibrated_budget_sends_the_asked_share_of_heads_to_exact_attention():
    import primeify
    from primeify.evaluate.calibrate import calibrate_probe_budget
    from primeify.layers.modes import EXACT

    model = _wrapped()
    batches = [torch.randn(1, 2, 9, 32, generator=torch.Generator().manual_seed(i)) for i in range(4)]
    budget = calibrate_probe_budget(model, lambda m, x: m(x), batches, exact_fraction=0.25)
    layers = list(primeify.prime_layers(model).values())
    exact = total = 0
    with torch.no_grad():
        primeify.set_policy(model, "probe", observe=True)
        for x in batches:  # the estimates on the teacher's hidden states, against the budget
            model(x)
            for layer in layers:
                exact += int((layer.last_probe_errors.amin(-1) > budget).sum())
                total += layer.last_probe_errors[..., 0].numel()
        primeify.set_policy(model, "probe", budget=budget)
        model(batches[0])
    assert exact == round(0.25 * total) or abs(exact / total - 0.25) <= 1 / total
    assert any((layer.last_modes == EXACT).any() for layer in layers)


def _probe_wrapped(**config):
    from helpers import GLOBAL_TARGETS, TinyAlternating

    import primeify

    torch.manual_seed(0)
    return primeify.wrap(TinyAlternating().eval(), "generic",
                         config={"targets": GLOBAL_TARGETS, "criterion": "probe", **config})


def test_routed_is_the_layer_s_criterion_at_its_own_budget_and_saliency_names_the_paper_s_router():
    import primeify
    from primeify.layers.modes import EXACT, MEAN
    from primeify.layers.policy import RoutedPolicy
    from primeify.layers.probe_policy import ProbePolicy

    model, x = _probe_wrapped(probe_rows=5, probe_modes="mean+surrogate"), torch.randn(1, 2, 9, 32)
    layers = list(primeify.prime_layers(model).values())
    with torch.no_grad():
        exact = model(x)
        primeify.set_policy(model, "routed")
        assert all(layer.policy == ProbePolicy(rows=5, cheap=("mean", "surrogate")) for layer in layers)
        primeify.apply_probe_budget(model, 0.0)
        assert_close(model(x), exact, rtol=1e-5, atol=1e-5)  # no cheap mode is free: every head exact
        assert all((layer.last_modes == EXACT).all() for layer in layers)
        primeify.apply_probe_budget(model, 1e9)  # the same policy object follows the layers' new budget
        model(x)
        assert all((layer.last_modes == MEAN).all() for layer in layers)
        primeify.set_policy(model, "saliency")
        assert all(isinstance(layer.policy, RoutedPolicy) for layer in layers)
    with pytest.raises(ValueError, match="budget must be a number >= 0"):
        primeify.apply_probe_budget(model, float("nan"))
    assert all(layer.probe_budget == 1e9 for layer in layers)  # refused: nothing changed


def test_the_probe_runs_no_router_unless_the_surrogate_is_among_its_modes(monkeypatch):
    import primeify
    from primeify.layers.router import HeadRouter

    calls = []
    forward = HeadRouter.forward
    monkeypatch.setattr(HeadRouter, "forward", lambda self, *a, **k: calls.append(1) or forward(self, *a, **k))
    x = torch.randn(1, 2, 9, 32)
    with torch.no_grad():
        model = primeify.set_policy(_probe_wrapped(probe_modes="mean+strided"), "routed")
        model(x)
        assert calls == [] and all(layer.last_saliency is None for layer in primeify.prime_layers(model).values())
        primeify.set_policy(model, "probe", cheap=("mean", "surrogate"))
        model(x)
        assert len(calls) == len(primeify.prime_layers(model))
