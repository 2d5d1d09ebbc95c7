"""Threshold calibration sees the teacher's own hidden states, as the distilled routers did."""

import pytest
import torch

import primeify
from primeify.convert import calibrate_thresholds

from helpers import GLOBAL_TARGETS, TinyAlternating


def test_calibration_quantiles_are_of_saliencies_on_the_teachers_hidden_states():
    torch.manual_seed(0)
    model = primeify.wrap(TinyAlternating(depth=6).eval(), "generic", config={"targets": GLOBAL_TARGETS})
    with torch.no_grad():  # trained-looking routers: not all alike
        for layer in primeify.prime_layers(model).values():
            layer.router.gate_out.normal_(std=2.0)
    data = [{"images": torch.randn(2, 9, 32, generator=torch.Generator().manual_seed(i))} for i in range(4)]
    tau = calibrate_thresholds(model, lambda m, x: {"out": m(x)}, data, 2, exact_fraction=0.25, mean_fraction=0.5)

    # Reference: the distill policy lets every layer's exact output flow on and records the routers' saliencies.
    primeify.set_policy(model, "distill")
    layers = list(primeify.prime_layers(model).values())
    saliencies = []
    with torch.no_grad():
        for start in (0, 2):
            model(torch.stack([d["images"] for d in data[start:start + 2]]))
            saliencies += [layer.last_saliency.flatten() for layer in layers]
    s = torch.cat(saliencies)
    assert tau == pytest.approx((float(torch.quantile(s, 0.5)), float(torch.quantile(s, 0.75))), rel=1e-5)


def test_stage2_trains_at_the_thresholds_that_are_exported(tmp_path, monkeypatch):
    from primeify.convert import convert
    from primeify.distill.trainer import Distiller

    seen = []
    original = Distiller._stage2_loss

    def recording(self, model, layers, images):
        out = original(self, model, layers, images)
        policy = next(iter(layers.values())).policy
        seen.append((policy.tau_low, policy.tau_high))
        return out

    monkeypatch.setattr(Distiller, "_stage2_loss", recording)
    fast = ["data.num_scenes=4", "data.val_samples=2", "data.views=2", "data.height=28", "data.width=28",
            "distill.stage1.epochs=1", "distill.stage2.epochs=1", "export.thresholds=calibrate"]
    summary = convert("pi3", tmp_path / "run", overrides=fast, log=lambda line: None)
    exported = (summary["thresholds"]["tau_low"], summary["thresholds"]["tau_high"])
    assert seen and set(seen) == {exported}
    assert exported != (0.01, 0.2)  # calibrated, not the recipe's fixed pair
