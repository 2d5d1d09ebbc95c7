"""The fidelity table: Prime and its baselines at the same exact-head share, against truth and teacher."""

import pytest
from helpers import randomize_

import primeify
from primeify.adapters import get_adapter
from primeify.data.synthetic import SyntheticScenes
from primeify.evaluate.table import ROWS, fidelity_table, format_fidelity_table


def test_rows_share_the_exact_heads_and_the_teacher_is_its_own_reference():
    adapter = get_adapter("pi3")
    model = primeify.wrap(adapter.tiny_model(), config={"tau_low": 0.05, "tau_high": 0.12})
    for seed, layer in enumerate(primeify.prime_layers(model).values()):
        randomize_(layer.router, seed)
    table = fidelity_table(adapter, model, [3], lambda views: [SyntheticScenes(2, views, 28, 28, seed=9)[i] for i in range(2)])
    rows = table["views"]["3"]
    assert set(ROWS) <= set(rows) and rows["samples"] == 2
    assert rows["teacher"]["mix"]["exact"] == 1.0 and rows["teacher"]["layer_cosine"] == 1.0
    assert rows["router+mean"]["mix"]["surrogate"] == 0.0
    assert rows["router+mean"]["mix"]["exact"] == pytest.approx(rows["prime"]["mix"]["exact"])
    assert set(rows["prime"]["vs_ground_truth"]) == {"abs_rel", "auc@30", "cd"}
    assert rows["prime"]["vs_teacher"]["auc@30"] <= 1.0 and rows["prime"]["layer_cosine"] < 1.0
    per_layer = rows["prime"]["layer_cosines"]
    assert list(per_layer) == adapter.targets(model) and sum(per_layer.values()) / 2 == pytest.approx(
        rows["prime"]["layer_cosine"])
    assert "router+mean" in format_fidelity_table(table)
