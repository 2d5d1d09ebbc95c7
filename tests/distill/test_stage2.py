"""Stage 2 in process: what it trains, and what it leaves alone."""

import pytest
import torch
from helpers import GLOBAL_TARGETS, TinyAlternating

import primeify
from primeify.distill.trainer import Distiller
from primeify.pipeline.recipe import validate_recipe


def tokens_dataset(n=4):
    return [{"images": torch.randn(2, 9, 32, generator=torch.Generator().manual_seed(i))} for i in range(n)]


@pytest.mark.parametrize("train_projections", [False, True])
def test_stage2_tunes_the_routed_path_s_own_projections_only_when_asked(tmp_path, train_projections):
    torch.manual_seed(0)
    model = primeify.wrap(TinyAlternating().eval(), "generic", config={"targets": GLOBAL_TARGETS, "dropout": 0.0,
                                                                       "tuned_projections": train_projections})
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    recipe = validate_recipe({"backbone": "generic", "distill": {
        "checkpoint_every": 100, "stage1": {"epochs": 0},
        "stage2": {"epochs": 2, "lr": 1e-2, "target": "both", "train_exact_projections": train_projections}}})
    summaries = Distiller(model, lambda m, x: {"out": m(x)}, tokens_dataset(), recipe["distill"], tmp_path, batch_size=2).fit()
    assert summaries[1].steps == 4 and set(summaries[1].losses) == {"outputs", "layers"}
    changed = {n for n, p in model.named_parameters() if not torch.equal(p, before[n])}
    tuned = {n for n in before if ".tuned." in n}
    assert bool(tuned) == train_projections
    assert changed & {n for n in before if ".router." in n or ".surrogate." in n}
    assert changed & tuned == tuned  # every tuned projection moved
    assert not changed - tuned - {n for n in before if ".router." in n or ".surrogate." in n}  # base never
    assert all(layer.policy.name == "exact" for layer in primeify.prime_layers(model).values())


def test_projections_need_layers_built_with_their_own():
    model = primeify.wrap(TinyAlternating().eval(), "generic", config={"targets": GLOBAL_TARGETS})
    recipe = validate_recipe({"backbone": "generic", "distill": {"stage2": {"train_exact_projections": True}}})
    with pytest.raises(ValueError, match="tuned_projections"):
        Distiller(model, lambda m, x: {"out": m(x)}, tokens_dataset(), recipe["distill"], "unused", batch_size=2)


def test_after_fit_the_new_modules_are_back_in_eval_mode_and_routing_is_deterministic(tmp_path):
    torch.manual_seed(0)
    model = primeify.wrap(TinyAlternating().eval(), "generic", config={"targets": GLOBAL_TARGETS, "dropout": 0.5})
    recipe = validate_recipe({"backbone": "generic", "distill": {
        "checkpoint_every": 100, "stage1": {"epochs": 1}, "stage2": {"epochs": 1}}})
    Distiller(model, lambda m, x: {"out": m(x)}, tokens_dataset(), recipe["distill"], tmp_path, batch_size=2).fit()
    assert not any(m.training for m in model.modules())  # surrogate dropout off in held-out reports
    primeify.set_policy(model, "fixed", fractions=(0.0, 1.0, 0.0))  # every head through the surrogate
    x = tokens_dataset(1)[0]["images"][None]
    with torch.no_grad():
        assert torch.equal(model(x), model(x))


@pytest.mark.parametrize("mix,modes", [("surrogate_exact", ("surrogate", "exact")), ("all", ("mean", "surrogate", "exact"))])
def test_stage2_mixes_the_modes_the_recipe_names(tmp_path, mix, modes):
    torch.manual_seed(0)
    model = primeify.wrap(TinyAlternating().eval(), "generic", config={"targets": GLOBAL_TARGETS})
    seen = set()
    for layer in primeify.prime_layers(model).values():
        layer.register_forward_hook(lambda m, a, out: seen.add((m.policy.name, getattr(m.policy, "modes", None))))
    recipe = validate_recipe({"backbone": "generic", "distill": {
        "checkpoint_every": 100, "stage1": {"epochs": 0}, "stage2": {"epochs": 1, "mix": mix}}})
    Distiller(model, lambda m, x: {"out": m(x)}, tokens_dataset(), recipe["distill"], tmp_path, batch_size=2).fit()
    assert {mode for name, mode in seen if name == "soft"} == {modes}


def test_tuned_projections_never_move_the_teacher(tmp_path):
    torch.manual_seed(0)
    original = TinyAlternating().eval()
    reference = {k: v.clone() for k, v in original.state_dict().items()}
    model = primeify.wrap(original, "generic", config={"targets": GLOBAL_TARGETS, "dropout": 0.0, "tuned_projections": True})
    sample = tokens_dataset(1)[0]
    teacher_outputs = []

    def forward(m, x):
        out = m(x)
        if all(layer.policy.name == "exact" for layer in primeify.prime_layers(m).values()):
            teacher_outputs.append(out.detach().clone())
        return {"out": out}

    recipe = validate_recipe({"backbone": "generic", "distill": {"checkpoint_every": 100, "stage1": {"epochs": 0},
                              "stage2": {"epochs": 3, "lr": 5e-2, "train_exact_projections": True}}})
    distiller = Distiller(model, forward, [sample, sample], recipe["distill"], tmp_path, batch_size=2)
    distiller.fit()
    assert len(teacher_outputs) == 3
    for out in teacher_outputs[1:]:
        assert torch.equal(out, teacher_outputs[0])  # the target stays the original model's
    layers = primeify.prime_layers(model)
    moved = [p for p, layer in layers.items() if not torch.equal(layer.tuned.qkv.weight, layer.base.qkv.weight)]
    assert moved == list(layers)  # the student's projections were tuned ...
    unwrapped = primeify.unwrap(model)
    for key, value in unwrapped.state_dict().items():  # ... and the original is what unwrap gives back, bit for bit
        assert torch.equal(value, reference[key]), key
    with torch.no_grad():
        batch = torch.stack([sample["images"], sample["images"]])
        torch.testing.assert_close(unwrapped(batch), teacher_outputs[0], rtol=0, atol=0)


@pytest.mark.parametrize("train_routers", [False, True])
def test_stage2_freezes_the_routers_unless_asked(tmp_path, train_routers):
    torch.manual_seed(0)
    model = primeify.wrap(TinyAlternating().eval(), "generic", config={"targets": GLOBAL_TARGETS, "dropout": 0.0})
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    recipe = validate_recipe({"backbone": "generic", "distill": {"checkpoint_every": 100, "stage1": {"epochs": 0},
                              "stage2": {"epochs": 2, "lr": 1e-2, "train_routers": train_routers}}})
    Distiller(model, lambda m, x: {"out": m(x)}, tokens_dataset(), recipe["distill"], tmp_path, batch_size=2).fit()
    changed = {n for n, p in model.named_parameters() if not torch.equal(p, before[n])}
    assert any(".surrogate." in n for n in changed)
    assert any(".router." in n for n in changed) == train_routers


def test_checkpoints_keep_the_routers_that_stage2_freezes(tmp_path):
    from primeify.distill.checkpoint import latest_checkpoint, load_checkpoint

    torch.manual_seed(0)
    model = primeify.wrap(TinyAlternating().eval(), "generic", config={"targets": GLOBAL_TARGETS})
    recipe = validate_recipe({"backbone": "generic", "distill": {"checkpoint_every": 1, "stage1": {"epochs": 1},
                              "stage2": {"epochs": 1}}})
    Distiller(model, lambda m, x: {"out": m(x)}, tokens_dataset(), recipe["distill"], tmp_path, batch_size=2).fit()
    saved = load_checkpoint(latest_checkpoint(tmp_path))["weights"]
    assert any(".router." in k for k in saved)
    for name, p in model.named_parameters():
        if ".router." in name or ".surrogate." in name:
            assert torch.equal(saved[name], p.detach()), name


@pytest.mark.parametrize("switch", [{"surrogate": "linear"}, {"residual": False}])
def test_ablations_without_surrogate_parameters_skip_stage2_and_still_train_the_routers(tmp_path, switch):
    torch.manual_seed(0)
    model = primeify.wrap(TinyAlternating().eval(), "generic", config={"targets": GLOBAL_TARGETS, **switch})
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    recipe = validate_recipe({"backbone": "generic", "distill": {"checkpoint_every": 100, "stage1": {"epochs": 1},
                              "stage2": {"epochs": 1}}})
    stages = Distiller(model, lambda m, x: {"out": m(x)}, tokens_dataset(), recipe["distill"], tmp_path, batch_size=2).fit()
    assert [s.steps for s in stages] == [2, 0]
    changed = {n for n, p in model.named_parameters() if not torch.equal(p, before[n])}
    assert changed and all(".router." in n for n in changed)
