"""Artifacts round-trip: every option that changes what an artifact holds or how it runs survives `convert` (or
`primeify.save`) and a load in a fresh process, bit for bit, and ``exact`` stays the unwrapped original.

The reference is the model in memory at the moment it is saved (`primeify.model.export.save` is spied on inside
`convert`), never a second load of the same files: a setting that save drops and load fills with a default would
otherwise agree with itself. `test_every_recipe_option_is_classified` makes a new option fail until it has a
case here or a reason why it does not reach the artifact.
"""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from roundtrip_driver import describe
from safetensors.torch import load_file, save_file

import primeify
from primeify.adapters import get_adapter
from primeify.cli import main
from primeify.layers.config import PrimeConfig
from primeify.model import export
from primeify.model.static import apply_plan, plan_on
from primeify.pipeline.recipe import SCHEMA
from primeify.teachers.source import resolve_teacher

TINY = ["data.num_scenes=2", "data.val_samples=2", "data.views=2", "data.height=28", "data.width=28",
        "distill.stage1.max_steps=1", "distill.stage2.max_steps=1", "surgery.min_tokens=0"]

# Conversions, each with the options it exercises (several per conversion keep the suite short).
CONVERSIONS = {
    "defaults": [],  # the probe criterion over mean and strided heads, its budget calibrated to an exact share
    "binary-absolute-fixed": ["surgery.criterion=saliency", "surgery.routing=binary", "surgery.query=mean",
                              "surgery.saliency=absolute", "export.thresholds=fixed", "export.tau_low=0.03",
                              "export.tau_high=0.06", "export.probe_budget=0.02"],
    "tuned-mean-context": ["distill.stage2.train_exact_projections=true", "surgery.context=mean", "surgery.min_tokens=20",
                           "surgery.criterion=saliency"],  # the paper's router, three modes
    "no-residual": ["surgery.residual=false", "surgery.router_hidden=8", "surgery.key_stride=2", "surgery.probe_rows=5"],
    "linear-surrogate": ["surgery.surrogate=linear", "surgery.surrogate_hidden=8", "distill.stage2.mix=all",
                         "surgery.probe_modes=mean+surrogate+strided"],  # the probe may choose the surrogate
}


def _static(model):
    plan, _ = plan_on(get_adapter("vggt").forward, model, [torch.rand(1, 2, 3, 28, 28)])
    apply_plan(model, plan)


def _strided_plan(model):
    """Every mode somewhere: heads strided, exact, mean and surrogate in turn."""
    apply_plan(model, {p: tuple((3, 2, 0, 1)[h % 4] for h in range(layer.num_heads))
                       for p, layer in primeify.prime_layers(model).items()})


def _per_layer_thresholds(model):
    for n, layer in enumerate(primeify.prime_layers(model).values()):
        layer.set_thresholds(1.0 + 0.1 * n, 2.0 + 0.3 * n)


# Settings changed in memory on the loaded "defaults" artifact, then saved with primeify.save.
CHANGES = {
    "static-plan": _static,  # from samples shorter than any gate: plan_on lifts it
    "strided-plan": _strided_plan,
    "runtime-min-tokens": lambda model: [layer.set_min_tokens(4096) for layer in primeify.prime_layers(model).values()],
    "applied-thresholds": lambda model: primeify.apply_thresholds(model, 0.5, 3.0),
    "applied-probe-budget": lambda model: primeify.apply_probe_budget(model, 0.2),
    "per-layer-thresholds": _per_layer_thresholds,
}

# Where each recipe option reaches the artifact: a case above, or why it does not.
OPTION_CASES = {
    "surgery.router_hidden": "no-residual", "surgery.surrogate_hidden": "linear-surrogate",
    "surgery.min_tokens": "tuned-mean-context", "surgery.saliency": "binary-absolute-fixed",
    "surgery.routing": "binary-absolute-fixed", "surgery.query": "binary-absolute-fixed",
    "surgery.context": "tuned-mean-context", "surgery.residual": "no-residual", "surgery.surrogate": "linear-surrogate",
    "distill.stage2.train_exact_projections": "tuned-mean-context", "distill.stage2.mix": "linear-surrogate",
    "surgery.key_stride": "no-residual", "surgery.criterion": "binary-absolute-fixed", "surgery.probe_rows": "no-residual",
    "surgery.probe_modes": "linear-surrogate", "export.probe_budget": "binary-absolute-fixed",
    "export.thresholds": "binary-absolute-fixed", "export.tau_low": "binary-absolute-fixed",
    "export.tau_high": "binary-absolute-fixed",
}
# They choose the thresholds (every case compares them), or shape training only; the weights it gives are compared.
NOT_IN_ARTIFACT = {
    "version", "backbone", "surgery.dropout", "surgery.targets", "export.exact_fraction", "export.mean_fraction",
    "export.max_auc_drop", "export.max_abs_rel", *(key for key in (
        "seed", "mixed_precision", "checkpoint_every", "keep_checkpoints", "log_every",
        *(f"{stage}.{k}" for stage in ("stage1", "stage2") for k in (
            "epochs", "max_steps", "lr", "weight_decay", "warmup_steps", "grad_accum", "max_grad_norm")),
        "stage1.peak_weight", "stage1.cos_weight", "stage2.temperature", "stage2.target", "stage2.train_routers")
        for key in [f"distill.{key}"]),
}
# PrimeConfig fields the recipe does not name as surgery keys: every case compares the whole config.
CONFIG_ONLY = {"tau_low", "tau_high", "probe_budget", "soft_temperature", "tuned_projections", "check_finite", "seed"}


def _flat(schema, prefix=""):
    for key, value in schema.items():
        yield from _flat(value, f"{prefix}{key}.") if isinstance(value, dict) else [f"{prefix}{key}"]


def test_every_recipe_option_is_classified():
    options = set(_flat(SCHEMA))
    unclassified = options - set(OPTION_CASES) - NOT_IN_ARTIFACT - {k for k in options if k.startswith("data.")}
    assert not unclassified, f"give these options a round-trip case in {__file__}: {sorted(unclassified)}"
    assert set(OPTION_CASES.values()) <= set(CONVERSIONS) and not (set(OPTION_CASES) & NOT_IN_ARTIFACT)
    fields = {f for f in PrimeConfig.__dataclass_fields__}
    surgery = {k.removeprefix("surgery.") for k in options if k.startswith("surgery.")}
    assert fields - surgery == CONFIG_ONLY, "a new PrimeConfig field: add it to CONFIG_ONLY or to the recipe"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Every case converted (or changed and saved), described in memory, then loaded in one fresh process."""
    root = tmp_path_factory.mktemp("roundtrip")
    images = torch.rand(1, 4, 3, 28, 28, generator=torch.Generator().manual_seed(0))  # 36 tokens a layer
    save_file({"images": images}, root / "images.safetensors")
    adapter, memory = get_adapter("vggt"), {}
    real_save = export.save

    def spy(model, path, **kwargs):
        out = real_save(model, path, **kwargs)
        state, tensors = describe(adapter, model, images)
        with torch.no_grad(), primeify.temporary_policy(model, "exact"):  # convert must leave the original untouched
            tensors.update({f"exact.{k}": v for k, v in adapter.forward(model, images).items()})
        memory[Path(path).name] = state, tensors
        return out

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(export, "save", spy)
        for name, overrides in CONVERSIONS.items():
            assert main(["convert", "--backbone", "vggt", "--out", str(root / name), *TINY, *overrides]) == 0, name
    summary = json.loads((root / "defaults" / "summary.json").read_text())
    for name, change in CHANGES.items():
        model = primeify.wrap(resolve_teacher(adapter, record=summary["teacher"])[0], artifact=root / "defaults")
        change(model)
        primeify.save(model, root / name)
        shutil.copy(root / "defaults" / "summary.json", root / name)  # the teacher the driver loads
        memory[name] = describe(adapter, model, images)
    jobs = [{"artifact": str(root / name), "images": str(root / "images.safetensors"), "out": str(root / f"{name}.fresh")}
            for name in memory]
    (root / "jobs.json").write_text(json.dumps(jobs))
    driver = Path(__file__).with_name("roundtrip_driver.py")
    subprocess.run([sys.executable, str(driver), str(root / "jobs.json")], check=True)
    fresh = {name: (json.loads((root / f"{name}.fresh.json").read_text()), load_file(root / f"{name}.fresh.safetensors"))
             for name in memory}
    return memory, fresh


@pytest.mark.parametrize("case", [*CONVERSIONS, *CHANGES])
def test_a_fresh_process_runs_the_artifact_as_the_saved_model_ran(runs, case):
    (state, tensors), (loaded_state, loaded) = runs[0][case], runs[1][case]
    assert loaded_state == state  # policy, thresholds, min_tokens, static plan and build config of every layer
    for key, value in tensors.items():
        if not key.startswith("exact."):
            assert torch.equal(loaded[key], value), key  # routed outputs, modes and weights, bit for bit
    for key in (k for k in loaded if k.startswith("unwrapped.")):
        name = key.removeprefix("unwrapped.")
        assert torch.equal(loaded[f"exact.{name}"], loaded[key]), name  # exact is the original function ...
        if f"exact.{name}" in tensors:  # ... and convert left the model it saved the original too
            assert torch.equal(tensors[f"exact.{name}"], loaded[key]), name


def test_the_cases_route(runs):
    """Not vacuous: the saved models route (their outputs differ from exact) except where a gate says exact."""
    memory, fresh = runs
    for case, (_, tensors) in memory.items():
        routes = not torch.equal(tensors["out.depth"], fresh[case][1]["exact.depth"])
        assert routes == (case != "runtime-min-tokens"), case
    modes = {case: {int(m) for k, v in tensors.items() if k.startswith("modes.") for m in v.unique()}
             for case, (_, tensors) in memory.items()}
    assert modes["binary-absolute-fixed"] <= {0, 2} and len(modes["defaults"]) >= 2
