"""Static plans: derived from the routed policy's own decisions, and run without routing decisions."""

import pytest
import torch
from helpers import randomize_

from primeify.layers.modes import EXACT, MEAN, STRIDED, SURROGATE
from primeify.model.static import StaticPolicy, derive_plan


def test_a_stable_head_keeps_its_mode_and_an_unstable_one_its_costliest_frequent_mode():
    counts = {"layer": torch.tensor([  # passes in mean, surrogate, exact, strided
        [10, 0, 0, 0],  # always mean
        [1, 9, 0, 0],  # surrogate in 90 %
        [5, 0, 5, 0],  # mean or exact: exact
        [0, 8, 2, 0],  # surrogate 80 %, exact 20 %: exact
        [0, 19, 1, 0],  # exact in 5 %, below 1 - stability: surrogate
        [5, 0, 0, 5],  # mean or strided: strided
        [0, 0, 5, 5],  # exact or strided: exact, the costlier though its value is smaller
    ])}
    plan, summary = derive_plan(counts, stability=0.9)
    assert plan == {"layer": (MEAN, SURROGATE, EXACT, EXACT, SURROGATE, STRIDED, EXACT)}
    assert summary["stable_heads"] == 2 + 1  # heads 0 and 1 (>= 90 %), head 4 (95 %)
    assert summary["heads"] == {"mean": 1, "surrogate": 2, "exact": 3, "strided": 1}
    with pytest.raises(ValueError, match="stability"):
        derive_plan(counts, stability=0.4)


def test_a_static_policy_gives_every_sample_the_plan_and_refuses_bad_modes():
    policy = StaticPolicy((MEAN, EXACT, SURROGATE))
    assert policy.assign(2).tolist() == [[0, 2, 1], [0, 2, 1]]
    assert policy.heads(EXACT) == [1]
    with pytest.raises(ValueError, match="one mode per head"):
        StaticPolicy((0, 4))


def _routed_teacher():
    import primeify
    from primeify.teachers import pretrained

    model = primeify.wrap(pretrained("vggt"), "vggt")  # trained: routing is not uniform
    primeify.set_policy(model, "routed")
    return model


def test_a_plan_of_the_routed_modes_gives_the_routed_output_without_routing():
    from torch.testing import assert_close

    import primeify
    from primeify.adapters import get_adapter
    from primeify.data.synthetic import SyntheticScenes
    from primeify.model.static import apply_plan

    adapter, model = get_adapter("vggt"), _routed_teacher()
    images = SyntheticScenes(1, 6, 84, 112, seed=1)[0]["images"][None]
    with torch.inference_mode():
        routed = adapter.forward(model, images)
        layers = primeify.prime_layers(model)
        plan = {p: tuple(layer.last_modes[0].tolist()) for p, layer in layers.items()}
        apply_plan(model, plan)
        calls: dict[str, list[int]] = {path: [] for path in layers}
        handles = [layer.router.register_forward_pre_hook(lambda m, a, k, path=path: calls[path].append(a[0].shape[1]),
                                                          with_kwargs=True)
                   for path, layer in layers.items()]
        static = adapter.forward(model, images)
    for handle in handles:
        handle.remove()
    for key in routed:
        assert_close(static[key], routed[key], rtol=1e-5, atol=1e-5, msg=key)
    # the router ran only where a surrogate needs it, on those heads alone (once per run of adjacent ones)
    assert {p: sum(c) for p, c in calls.items()} == {p: sum(m == SURROGATE for m in modes) for p, modes in plan.items()}
    assert sum(map(len, calls.values())) > 0
    assert all(isinstance(layer.policy, StaticPolicy) for layer in layers.values())


def test_a_static_layer_compiles_as_one_graph():
    from primeify.layers.attention import PrimeAttention
    from primeify.layers.reference import ReferenceAttention
    from primeify.layers.spec import AttentionSpec

    torch.manual_seed(0)
    # q/k norm, no RoPE: VGGT's and Pi3's RoPE size their tables from the positions' maximum, a data-dependent
    # size where a full graph must break (README, "Static plans")
    layer = PrimeAttention(ReferenceAttention(64, 4, qk_norm=True, rope=False), AttentionSpec()).eval()
    layer.policy = StaticPolicy((MEAN, SURROGATE, EXACT, SURROGATE))
    x = torch.randn(2, 96, 64)
    with torch.inference_mode():
        eager = layer(x)
        compiled = torch.compile(layer, fullgraph=True, backend="eager")(x)  # a graph break would raise
    torch.testing.assert_close(compiled, eager)


def test_an_artifact_carries_its_plan_and_refuses_one_that_does_not_fit(tmp_path):
    import json

    import primeify
    from primeify.adapters import get_adapter
    from primeify.errors import ArtifactError
    from primeify.model.export import CONFIG_NAME, write_static_plan

    adapter = get_adapter("vggt")
    model = primeify.wrap(adapter.tiny_model(), "vggt")
    primeify.save(model, tmp_path / "a")
    plan = {p: (MEAN, SURROGATE, EXACT, EXACT) for p in primeify.prime_layers(model)}
    write_static_plan(tmp_path / "a", plan, {"how": "test"})
    loaded = primeify.wrap(adapter.tiny_model(), "vggt", artifact=tmp_path / "a")
    policies = {p: layer.policy for p, layer in primeify.prime_layers(loaded).items()}
    assert policies == {p: StaticPolicy(m) for p, m in plan.items()}
    meta = json.loads((tmp_path / "a" / CONFIG_NAME).read_text())
    meta["static_plan"] = {p: [0, 1] for p in plan}  # 2 heads for 4-head layers
    (tmp_path / "a" / CONFIG_NAME).write_text(json.dumps(meta))
    fresh = adapter.tiny_model()
    with pytest.raises(ArtifactError, match="head counts"):
        primeify.wrap(fresh, "vggt", artifact=tmp_path / "a")
    assert not primeify.prime_layers(fresh)  # refused before any change


@pytest.mark.parametrize("modes", [(MEAN, EXACT), (SURROGATE, MEAN), (EXACT, SURROGATE)])
@pytest.mark.parametrize("value, message", [(float("nan"), "1 NaN and 0 Inf"), (float("inf"), "0 NaN and 1 Inf")])
def test_a_static_plan_still_refuses_non_finite_inputs_in_any_token(modes, value, message):
    from primeify.errors import NonFiniteInputError
    from primeify.layers.attention import PrimeAttention
    from primeify.layers.reference import ReferenceAttention
    from primeify.layers.spec import AttentionSpec

    layer = PrimeAttention(ReferenceAttention(32, 2, qk_norm=False, rope=False), AttentionSpec()).eval()
    layer.policy = StaticPolicy(modes)
    x = torch.randn(1, 10, 32)
    x[0, 9, 5] = value  # the last token: the check reads the first token's outputs
    with torch.no_grad(), pytest.raises(NonFiniteInputError, match=message):
        layer(x)


def test_a_static_layer_at_inference_takes_the_routed_layers_copies_with_the_same_output():
    from primeify.layers.attention import PrimeAttention
    from primeify.layers.reference import ReferenceAttention
    from primeify.layers.spec import AttentionSpec

    torch.manual_seed(0)
    layer = PrimeAttention(ReferenceAttention(96, 6, qk_norm=True, rope=True), AttentionSpec()).eval()
    randomize_(layer.router, seed=1)  # trained-like gates: each head pools its own way
    layer.policy = StaticPolicy((SURROGATE, MEAN, EXACT, SURROGATE, SURROGATE, MEAN))  # the router on runs [0], [3, 4]
    x = torch.randn(2, 96, 96)
    pos = torch.randint(0, 10, (2, 96, 2))
    routed = []
    original = layer._routed
    layer._routed = lambda *a: routed.append(1) or original(*a)
    with torch.inference_mode():
        fast = layer(x, pos=pos)  # per-head copies and the chunked surrogate
    graph = layer(x, pos=pos).detach()  # under autograd: the whole-tensor form torch.compile traces
    assert routed == [1]
    torch.testing.assert_close(fast, graph)


def test_a_plan_from_samples_shorter_than_the_gate_records_the_routers_decisions():
    import primeify
    from primeify.adapters import get_adapter
    from primeify.data.synthetic import SyntheticScenes
    from primeify.model.static import plan_on

    model = _routed_teacher()
    layers = primeify.prime_layers(model)
    for layer in layers.values():
        layer.set_min_tokens(10**6)  # every sample below the gate
    images = SyntheticScenes(1, 4, 70, 84, seed=1)[0]["images"][None]
    plan, summary = plan_on(get_adapter("vggt").forward, model, [images])
    assert summary["heads"]["exact"] < summary["total_heads"]  # not all exact, as the gate alone would record
    assert all(layer.min_tokens == 10**6 for layer in layers.values())  # the gate is back after the plan
