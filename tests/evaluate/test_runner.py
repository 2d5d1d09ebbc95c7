"""`primeify eval` end to end, and the geometry it relies on."""

import json

import pytest
import torch

import primeify
from primeify.adapters import get_adapter
from primeify.cli import main
from primeify.data.synthetic import SyntheticScenes
from primeify.evaluate.runner import evaluate
from primeify.teachers.source import resolve_teacher


@pytest.mark.parametrize("backbone", ["vggt", "vggt-omega", "pi3", "da3"])
def test_every_adapter_maps_its_outputs_to_common_geometry(backbone):
    if backbone == "da3":
        pytest.importorskip("depth_anything_3")
    adapter = get_adapter(backbone)
    model = adapter.tiny_model().eval()
    side = adapter.patch_size * 2
    with torch.no_grad():
        geometry = adapter.geometry(adapter.forward(model, torch.rand(1, 3, 3, side, side)), side, side)
    assert geometry["depth"].shape == (1, 3, side, side)
    assert geometry["extrinsics"].shape == (1, 3, 3, 4)
    assert geometry["points"].shape == (1, 3, side, side, 3)


def test_exact_artifact_gives_perfect_fidelity_and_equal_ground_truth_scores():
    """With thresholds that send every head to exact attention, Prime is the teacher: an independent check."""
    adapter = get_adapter("vggt")
    model = primeify.wrap(adapter.tiny_model().eval(), config={"tau_low": 0.0, "tau_high": 1e-9})
    samples = [SyntheticScenes(2, 3, 28, 28, seed=5)[i] for i in range(2)]
    report = evaluate(adapter, model, samples)
    assert report["routing"]["mix"]["exact"] == 1.0
    assert all(f["cosine"] == pytest.approx(1.0) and f["rel_error"] < 1e-6 for f in report["layer_fidelity"].values())
    assert report["fidelity"]["abs_rel"] < 1e-5 and report["fidelity"]["delta"] == 1.0
    gt = report["ground_truth"]
    for key in gt["teacher"]:
        assert gt["prime"][key] == pytest.approx(gt["teacher"][key], abs=1e-5), key


def test_eval_command_on_a_demo_artifact(tmp_path, capsys):
    out = tmp_path / "art"
    fast = ["data.num_scenes=2", "data.val_samples=2", "data.views=2", "data.height=28", "data.width=28",
            "distill.stage1.epochs=1", "distill.stage2.epochs=1"]
    assert main(["convert", "--backbone", "pi3", "--out", str(out), *fast]) == 0
    capsys.readouterr()
    assert main(["eval", "--backbone", "pi3", "--artifact", str(out), "--samples", "2", "--views", "2",
                 "--height", "28", "--width", "28", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["samples"] == 2 and sum(report["routing"]["mix"].values()) == pytest.approx(1.0)
    assert set(report["ground_truth"]["prime"]) >= {"abs_rel", "delta", "rra@30", "auc@30", "cd", "acc_median"}
    adapter = get_adapter("pi3")
    assert list(report["layer_fidelity"]) == adapter.targets(resolve_teacher(adapter)[0])  # the shipped teacher's


def test_eval_refuses_a_missing_artifact(tmp_path, capsys):
    assert main(["eval", "--backbone", "vggt", "--artifact", str(tmp_path / "none")]) == 2
    assert "is not a primeify artifact: primeify_config.json is missing" in capsys.readouterr().err
