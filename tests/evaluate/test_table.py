"""The fidelity table: Prime and its baselines at the same exact-head share, against truth and teacher."""

import pytest
from helpers import randomize_

import primeify
from primeify.adapters import get_adapter
from primeify.data.synthetic import SyntheticScenes
from primeify.evaluate.table import ROWS, fidelity_table, format_fidelity_table
from primeify.model.static import apply_plan


def test_rows_share_the_exact_heads_and_the_teacher_is_its_own_reference():
    adapter = get_adapter("pi3")
    model = primeify.wrap(adapter.tiny_model(), config={"tau_low": 0.05, "tau_high": 0.12})
    for seed, layer in enumerate(primeify.prime_layers(model).values()):
        randomize_(layer.router, seed)
    table = fidelity_table(adapter, model, [3], lambda views: [SyntheticScenes(2, views, 28, 28, seed=9)[i] for i in range(2)])
    rows = table["views"]["3"]
    assert {"teacher", "prime", "random", "router+mean"} <= set(rows) and rows["samples"] == 2 and "merge" not in rows
    assert "measured" not in rows and set(rows) <= {*ROWS, "samples"}  # the measured criterion needs a budget
    assert rows["teacher"]["mix"]["exact"] == 1.0 and rows["teacher"]["layer_cosine"] == 1.0
    assert rows["router+mean"]["mix"]["surrogate"] == 0.0
    assert rows["router+mean"]["mix"]["exact"] == pytest.approx(rows["prime"]["mix"]["exact"])
    assert set(rows["prime"]["vs_ground_truth"]) == {"abs_rel", "auc@30", "cd"}
    assert rows["prime"]["vs_teacher"]["auc@30"] <= 1.0 and rows["prime"]["layer_cosine"] < 1.0
    per_layer = rows["prime"]["layer_cosines"]
    assert list(per_layer) == adapter.targets(model) and sum(per_layer.values()) / 2 == pytest.approx(
        rows["prime"]["layer_cosine"])
    assert "router+mean" in format_fidelity_table(table)
    assert rows["prime"]["cost"] > 0 and rows["teacher"]["cost"] == 1.0  # at 27 tokens routing costs more than exact
    rival = {"row": "measured", "policy": "probe", "options": {"budget": float("inf")}, "cost": 0.0, "prime_cost": 0.0}
    free = fidelity_table(adapter, model, [3], lambda views: [SyntheticScenes(1, views, 28, 28, seed=9)[0]],
                          rival=lambda views: rival)["views"]["3"]["measured"]
    assert free["mix"]["mean"] == 1.0 and free["cost"] > 0  # nothing exact: only the decision costs


def test_the_rival_criterion_is_calibrated_to_prime_s_cost():
    from primeify.evaluate.table import equal_cost_rival

    adapter = get_adapter("pi3")
    model = primeify.wrap(adapter.tiny_model(), config={"criterion": "probe", "probe_budget": 0.05})
    for seed, layer in enumerate(primeify.prime_layers(model).values()):
        randomize_(layer.router, seed)
    samples = [SyntheticScenes(2, 3, 28, 28, seed=9)[i] for i in range(2)]
    batches = [s["images"][None] for s in samples]
    candidates = (0.0, 0.5, 1.0)
    rival = equal_cost_rival(adapter, model, batches, candidates)
    assert rival["row"] == "saliency" and set(rival["options"]) == {"tau_low", "tau_high"}
    # each candidate alone gives its own cost: the rival's is the one closest to Prime's
    costs = []
    for e in candidates:
        point = equal_cost_rival(adapter, model, batches, (e,))
        costs.append(point["cost"])
    assert rival["cost"] in costs and all(abs(rival["cost"] - rival["prime_cost"]) <= abs(c - rival["prime_cost"]) + 1e-12
                                          for c in costs)
    rows = fidelity_table(adapter, model, [3], lambda views: samples, rival=lambda views: rival)["views"]["3"]
    assert rows["prime"]["cost"] == pytest.approx(rival["prime_cost"]) and rows["saliency"]["cost"] == pytest.approx(
        rival["cost"])
    assert "router+mean" not in rows  # the router's own ablation only beside its criterion


def test_merging_rows_at_ratio_zero_are_the_teacher_and_prime_and_the_static_row_follows_its_plan():
    adapter = get_adapter("vggt")
    model = primeify.wrap(adapter.tiny_model(), config={"tau_low": 0.05, "tau_high": 0.12})
    for seed, layer in enumerate(primeify.prime_layers(model).values()):
        randomize_(layer.router, seed)
    data = SyntheticScenes(2, 3, 28, 28, seed=9)

    def table(merge, views=3):
        return fidelity_table(adapter, model, [views], lambda v: [data[i] for i in range(2)], merge=merge)

    rows = table(0.0)["views"]["3"]
    assert "static" not in rows
    assert rows["merge"]["vs_teacher"]["abs_rel"] == 0.0 and rows["merge"]["layer_cosine"] == pytest.approx(1.0)
    for key in ("mix", "vs_ground_truth", "vs_teacher", "layer_cosine"):
        assert rows["prime+merge"][key] == pytest.approx(rows["prime"][key])
    merged = table(0.5)
    rows = merged["views"]["3"]
    assert rows["merge"]["mix"]["exact"] == 1.0 and rows["merge"]["layer_cosine"] < 1.0
    assert rows["prime+merge"]["layer_cosine"] < 1.0 and "prime+merge" in format_fidelity_table(merged)
    assert not primeify.merged_layers(model)  # the table leaves the model unmerged
    apply_plan(model, {path: (2,) * layer.num_heads for path, layer in primeify.prime_layers(model).items()})
    rows = table(None)["views"]["3"]
    assert "merge" not in rows and rows["static"]["mix"]["exact"] == 1.0
    assert rows["static"]["vs_teacher"]["abs_rel"] == pytest.approx(0.0, abs=1e-6)  # every head exact: the teacher


def test_random_heads_spend_prime_s_decision_cost_on_more_exact_heads():
    from primeify.evaluate.table import equal_cost_fractions
    from primeify.model.cost import layer_cost

    adapter = get_adapter("pi3")
    model = primeify.wrap(adapter.tiny_model(), config={"criterion": "probe"})
    layer = next(iter(primeify.prime_layers(model).values()))
    mix = {"mean": 0.3, "surrogate": 0.0, "exact": 0.2, "strided": 0.5}
    fractions = dict(zip(("mean", "surrogate", "exact", "strided"), equal_cost_fractions(layer, mix, 560)))
    assert sum(fractions.values()) == pytest.approx(1.0) and fractions["exact"] > mix["exact"]
    assert fractions["mean"] / fractions["strided"] == pytest.approx(mix["mean"] / mix["strided"])  # in proportion
    assert layer_cost(layer, fractions, 560, "none") == pytest.approx(layer_cost(layer, mix, 560, "routed"))
