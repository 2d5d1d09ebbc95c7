"""Probe rows: the estimated errors of the cheap modes, against a float64 computation written per row."""

import math

import torch
from torch.testing import assert_close

from primeify.probe import probe_errors, probe_indices


def test_probe_rows_spread_over_the_sequence_and_take_every_token_when_few():
    assert probe_indices(100, 5).tolist() == [0, 25, 50, 74, 99]
    assert probe_indices(4, 64).tolist() == [0, 1, 2, 3]


def test_probe_errors_match_a_per_row_float64_reference():
    g = torch.Generator().manual_seed(0)
    B, H, N, d, C = 2, 3, 40, 8, 24
    q, k, v = (torch.randn(B, H, N, d, generator=g) for _ in range(3))
    w = torch.randn(C, H * d, generator=g)
    scale, rows, stride = d ** -0.5, 10, 4
    got = probe_errors(q, k, v, scale, w, rows=rows, stride=stride)
    index = probe_indices(N, rows)
    for b in range(B):
        for h in range(H):
            qh, kh, vh, wh = q[b, h].double(), k[b, h].double(), v[b, h].double(), w[:, h * d:(h + 1) * d].double()
            errors = {"mean": 0.0, "strided": 0.0}
            energy = 0.0
            for i in index.tolist():
                weights = torch.softmax(qh[i] @ kh.T * scale, dim=0)
                exact = weights @ vh
                kept = list(range(0, N, stride))
                sw = torch.exp(qh[i] @ kh[kept].T * scale) * stride  # each kept key stands for `stride` keys
                strided = (sw / sw.sum()) @ vh[kept]
                errors["mean"] += float(((exact - vh.mean(0)) @ wh.T).square().sum()) / rows
                errors["strided"] += float(((exact - strided) @ wh.T).square().sum()) / rows
                energy += float((exact @ wh.T).square().sum()) / rows
            for mode, value in errors.items():
                assert math.isclose(float(got[mode][b, h]), value, rel_tol=1e-4), (mode, b, h)
                assert math.isclose(float(got[f"{mode}_relative"][b, h]), value / energy, rel_tol=1e-4)


def test_a_head_that_attends_uniformly_costs_nothing_on_mean_pooling():
    q = torch.zeros(1, 1, 16, 4)  # every logit 0: uniform attention, exactly the mean of V
    v = torch.randn(1, 1, 16, 4)
    got = probe_errors(q, torch.randn(1, 1, 16, 4), v, 0.5)
    assert_close(got["mean"], torch.zeros(1, 1), atol=1e-10, rtol=0)


def _wrapped():
    from helpers import GLOBAL_TARGETS, TinyAlternating

    import primeify

    torch.manual_seed(0)
    return primeify.wrap(TinyAlternating().eval(), "generic", config={"targets": GLOBAL_TARGETS})


def test_the_probe_policy_routes_by_estimated_error_and_observes_without_changing_the_output():
    import primeify
    from primeify.policy import EXACT, MEAN

    model, x = _wrapped(), torch.randn(2, 2, 9, 32)
    layers = primeify.prime_layers(model).values()
    with torch.no_grad():
        exact = model(x)
        primeify.set_policy(model, "probe")  # no budget: observe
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
    from primeify.calibrate import calibrate_probe_budget
    from primeify.policy import EXACT

    model = _wrapped()
    batches = [torch.randn(1, 2, 9, 32, generator=torch.Generator().manual_seed(i)) for i in range(4)]
    budget = calibrate_probe_budget(model, lambda m, x: m(x), batches, exact_fraction=0.25)
    layers = list(primeify.prime_layers(model).values())
    exact = total = 0
    with torch.no_grad():
        primeify.set_policy(model, "probe")
        for x in batches:  # the estimates on the teacher's hidden states, against the budget
            model(x)
            for layer in layers:
                exact += int((layer.last_probe_errors.amin(-1) > budget).sum())
                total += layer.last_probe_errors[..., 0].numel()
        primeify.set_policy(model, "probe", budget=budget)
        model(batches[0])
    assert exact == round(0.25 * total) or abs(exact / total - 0.25) <= 1 / total
    assert any((layer.last_modes == EXACT).any() for layer in layers)
