"""Threshold calibration sees the teacher's own hidden states, as the distilled routers did."""

import pytest
import torch
from helpers import GLOBAL_TARGETS, TinyAlternating

import primeify
from primeify.evaluate.calibrate import calibrate_thresholds


def test_calibration_quantiles_are_of_saliencies_on_the_teachers_hidden_states():
    torch.manual_seed(0)
    model = primeify.wrap(TinyAlternating(depth=6).eval(), "generic", config={"targets": GLOBAL_TARGETS})
    with torch.no_grad():  # trained-looking routers: not all alike
        for layer in primeify.prime_layers(model).values():
            layer.router.gate_out.normal_(std=2.0)
    data = [{"images": torch.randn(2, 9, 32, generator=torch.Generator().manual_seed(i))} for i in range(4)]
    batches = [torch.stack([d["images"] for d in data[i:i + 2]]) for i in (0, 2)]
    tau = calibrate_thresholds(model, lambda m, x: {"out": m(x)}, batches, exact_fraction=0.25, mean_fraction=0.5)

    # Reference: stage 1 lets every layer's exact output flow on and records the routers' saliencies.
    from primeify.distill.stage1 import Stage1Policy

    layers = list(primeify.prime_layers(model).values())
    for layer in layers:
        layer.policy = Stage1Policy()
    saliencies = []
    with torch.no_grad():
        for start in (0, 2):
            model(torch.stack([d["images"] for d in data[start:start + 2]]))
            saliencies += [layer.last_saliency.flatten() for layer in layers]
    s = torch.cat(saliencies)
    assert tau == pytest.approx((float(torch.quantile(s, 0.5)), float(torch.quantile(s, 0.75))), rel=1e-5)


def test_stage2_trains_at_the_thresholds_that_are_exported(tmp_path, monkeypatch):
    from primeify.distill.trainer import Distiller
    from primeify.pipeline.convert import convert

    seen = []
    original = Distiller._stage2_loss

    def recording(self, model, layers, images):
        out = original(self, model, layers, images)
        layer = next(iter(layers.values()))
        seen.append(layer.policy.routing_thresholds(layer.thresholds))  # what the soft policy trains at
        return out

    monkeypatch.setattr(Distiller, "_stage2_loss", recording)
    fast = ["data.num_scenes=4", "data.val_samples=2", "data.views=2", "data.height=28", "data.width=28",
            "distill.stage1.epochs=1", "distill.stage2.epochs=1", "export.thresholds=calibrate"]
    summary = convert("pi3", tmp_path / "run", overrides=fast, log=lambda line: None)
    exported = (summary["thresholds"]["tau_low"], summary["thresholds"]["tau_high"])
    assert seen and set(seen) == {exported}
    assert exported != (0.01, 0.2)  # calibrated, not the recipe's fixed pair


@pytest.fixture(scope="module", params=["probe", "saliency"])
def artifact(request, tmp_path_factory):
    """An artifact of each criterion: calibration moves the probe's budget, or the router's thresholds."""
    from primeify.cli import main

    out = tmp_path_factory.mktemp("calibrate") / "art"
    fast = ["data.num_scenes=4", "data.val_samples=2", "data.views=3", "data.height=28", "data.width=28",
            "distill.stage1.epochs=1", "distill.stage2.epochs=1", f"surgery.criterion={request.param}"]
    assert main(["convert", "--backbone", "pi3", "--out", str(out), *fast]) == 0
    return out


CALIBRATE = ["calibrate", "--backbone", "pi3", "--samples", "3", "--views", "3", "--height", "28", "--width", "28"]


def test_calibrate_meets_an_exact_budget_and_writes_the_tradeoff(artifact, capsys):
    import json

    from primeify.cli import main
    from primeify.model.export import read_artifact

    capsys.readouterr()
    assert main([*CALIBRATE, "--artifact", str(artifact), "--target", "exact=0.25", "--json"]) == 0
    record = json.loads(capsys.readouterr().out)
    assert record["reachable"] and record["chosen"]["mix"]["exact"] <= 0.25
    assert len(record["explored"]) >= 5  # the trade-off it explored
    saved = read_artifact(artifact)
    if saved.config.criterion == "probe":
        assert saved.summary["probe_calibration"]["chosen"]["budget"] == record["chosen"]["budget"]
        assert set(saved.probe_budget.values()) == {record["chosen"]["budget"]}
    else:
        assert saved.summary["calibration"]["chosen"]["tau_high"] == record["chosen"]["tau_high"]
        assert {t["tau_high"] for t in saved.thresholds.values()} == {record["chosen"]["tau_high"]}
    # the cheapest point: no explored row with fewer exact heads met the budget and was passed over
    assert all(r["mix"]["exact"] >= record["chosen"]["mix"]["exact"] for r in record["explored"]
               if r["mix"]["exact"] <= 0.25)


def test_an_unreachable_target_is_reported_with_the_closest_point_and_changes_nothing(artifact, capsys):
    from primeify.cli import main

    before = (artifact / "primeify_config.json").read_text()
    assert main([*CALIBRATE, "--artifact", str(artifact), "--target", "exact=0", "--target", "abs_rel=0"]) == 1
    err = capsys.readouterr().err
    assert "no explored point meets exact=0, abs_rel=0; the closest is exact share 0.000" in err
    assert (artifact / "primeify_config.json").read_text() == before


def test_bad_targets_are_usage_errors(artifact, capsys):
    from primeify.cli import main

    with pytest.raises(SystemExit) as info:
        main([*CALIBRATE, "--artifact", str(artifact), "--target", "exactly=0.1"])
    assert info.value.code == 2 and "KEY one of exact, auc_drop, abs_rel" in capsys.readouterr().err


def test_convert_meets_a_fidelity_floor_named_in_the_recipe(tmp_path):
    from primeify.pipeline.convert import convert

    fast = ["data.num_scenes=4", "data.val_samples=2", "data.views=3", "data.height=28", "data.width=28",
            "distill.stage1.epochs=1", "distill.stage2.epochs=1", "export.thresholds=calibrate", "export.max_abs_rel=0.002"]
    summary = convert("pi3", tmp_path / "run", overrides=fast, log=lambda line: None)
    record = summary["calibration"]
    assert record["reachable"] and record["chosen"]["abs_rel_vs_teacher"] <= 0.002
    assert summary["probe_budget"]["budget"] == record["chosen"]["budget"]  # the probe criterion's knob
    cheaper = [r for r in record["explored"] if r["mix"]["exact"] < record["chosen"]["mix"]["exact"]]
    assert all(r["abs_rel_vs_teacher"] > 0.002 for r in cheaper)  # nothing cheaper met the floor


@pytest.mark.slow
def test_calibrate_static_writes_a_plan_that_eval_and_wrap_then_run(artifact, tmp_path, capsys):
    import json
    import shutil

    from primeify.cli import main
    from primeify.model.export import read_artifact
    from primeify.teachers import pretrained

    planned = tmp_path / "planned"
    shutil.copytree(artifact, planned)
    assert main([*CALIBRATE, "--artifact", str(planned), "--static", "--static-views", "2,4", "--json"]) == 0
    record = json.loads(capsys.readouterr().out)
    assert sum(record["heads"].values()) == record["total_heads"] and set(record["output_errors_vs_teacher"]) == {"2", "4"}
    plan = read_artifact(planned).static_plan
    assert plan is not None and read_artifact(artifact).static_plan is None  # written to the copy only
    model = primeify.wrap(pretrained("pi3"), "pi3", artifact=planned)
    assert {p: layer.policy.modes for p, layer in primeify.prime_layers(model).items()} == plan
    assert main(["eval", "--backbone", "pi3", "--artifact", str(planned), "--samples", "1", "--views", "3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["routing"]["policy"] == "static"
    # the table: static against routed Prime, and token merging alone and before routing
    assert main(["eval", "--backbone", "pi3", "--artifact", str(planned), "--samples", "1", "--views", "3",
                 "--merge", "0.5", "--merge-every", "2", "--json"]) == 0
    table = json.loads(capsys.readouterr().out)
    rival = {"probe": ["saliency"], "saliency": ["measured"]}[read_artifact(planned).config.criterion]
    by_router = ["router+mean"] if rival == ["measured"] else []  # the router's own ablation, beside its criterion
    assert table["rows"] == ["teacher", "prime", *rival, "random", *by_router, "static", "merge", "prime+merge"]
    assert table["views"]["3"]["teacher"]["cost"] == 1.0 and table["views"]["3"]["rival"]["row"] == rival[0]
    assert table["merge"] == {"ratio": 0.5, "plan_every": 2} and table["views"]["3"]["merge"]["mix"]["exact"] == 1.0
    with pytest.raises(SystemExit) as exit_info:
        main(["eval", "--backbone", "pi3", "--artifact", str(planned), "--policy", "static", "--merge", "0.5"])
    assert exit_info.value.code == 2 and "drop --policy" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:  # a plan is needed to run one
        main(["eval", "--backbone", "pi3", "--artifact", str(artifact), "--policy", "static", "--samples", "1"])
    assert exit_info.value.code == 2 and "calibrate --artifact" in capsys.readouterr().err
