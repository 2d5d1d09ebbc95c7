"""Head damage and the plan it implies, on a tiny VGGT twin."""

import pytest
import torch
from torch.testing import assert_close

import primeify
from primeify.adapters import get_adapter
from primeify.analyze.damage import CRITERIA, DAMAGE_METRICS, head_damage, spearman
from primeify.evaluate.compare import output_errors, run_under
from primeify.layers.modes import EXACT, MEAN
from primeify.layers.policy import StaticPolicy
from primeify.model.static import plan_by_damage


def test_spearman_against_the_closed_form_and_with_ties():
    x, y = [1.0, 2.0, 3.0, 4.0, 5.0], [2.0, 1.0, 4.0, 3.0, 5.0]
    d2 = sum((a - b) ** 2 for a, b in zip([1, 2, 3, 4, 5], [2, 1, 4, 3, 5]))
    assert spearman(x, y) == pytest.approx(1 - 6 * d2 / (5 * (25 - 1)))
    assert spearman([1, 1, 2], [3, 3, 4]) == pytest.approx(1.0)  # tied ranks averaged on both sides
    assert spearman([1, 2, 3], [5, 5, 5]) == 0.0


@pytest.fixture(scope="module")
def tiny():
    adapter = get_adapter("vggt")
    model = primeify.wrap(adapter.tiny_model(seed=0).eval(), "vggt")
    images = [torch.rand(3, 3, 28, 28, generator=torch.Generator().manual_seed(i)) for i in range(2)]
    return adapter, model, images, head_damage(adapter, model, images, modes=("mean",), rows=8)


def test_a_head_s_damage_is_the_model_with_that_head_alone_on_mean_pooling(tiny):
    adapter, model, images, report = tiny
    layers = primeify.prime_layers(model)
    first = report["heads"][1]  # layer 0, head 1
    layer = layers[first["layer"]]
    plan = [int(EXACT)] * layer.num_heads
    plan[first["head"]] = int(MEAN)
    errors = []
    for image in images:  # recomputed by hand: every other layer exact, this one on its one-head plan
        teacher = run_under(adapter.forward, model, image[None], "exact")
        primeify.set_policy(model, "exact")
        layer.policy = StaticPolicy(tuple(plan))
        with torch.no_grad():
            out = adapter.forward(model, image[None])
        primeify.set_policy(model, "exact")
        per_output = output_errors(out, teacher.outputs)
        errors.append(sum(per_output.values()) / len(per_output))
    assert_close(torch.tensor(first["damage"]["mean"]["output"]), torch.tensor(sum(errors) / len(errors)))
    assert all(layer.policy.name == "exact" for layer in layers.values())  # the analysis leaves the policies as found
    heads = sum(la.num_heads for la in layers.values())
    assert len(report["heads"]) == heads and set(report["spearman"]) == set(CRITERIA)
    assert all(set(h["damage"]["mean"]) == set(DAMAGE_METRICS) for h in report["heads"])
    assert any(h["damage"]["mean"]["output"] > 0 for h in report["heads"])


def test_the_damage_plan_spends_its_exact_heads_where_the_damage_is_largest(tiny):
    _, model, _, report = tiny
    plan, summary = plan_by_damage(report, exact_share=0.25)
    heads = report["heads"]
    budget = round(0.25 * len(heads))
    worst = sorted(heads, key=lambda h: -h["damage"]["mean"]["output"])[:budget]
    chosen = {(h["layer"], h["head"]) for h in worst}
    got = {(path, i) for path, modes in plan.items() for i, m in enumerate(modes) if m == int(EXACT)}
    assert got == chosen and summary["heads"]["exact"] == budget
    assert summary["heads"]["mean"] == len(heads) - budget  # the only measured cheap mode
    primeify.model.static.apply_plan(model, plan)  # a plan the model takes
    primeify.set_policy(model, "exact")
    with pytest.raises(ValueError, match="exact_share"):
        plan_by_damage(report, exact_share=1.5)
