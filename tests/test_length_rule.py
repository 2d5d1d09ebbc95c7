"""On the trained pi3-s teacher, relative saliency keeps the routing mix from 4 to 16 views; absolute does not."""

import pytest
import torch

import primeify
from primeify.data.synthetic import SyntheticScenes
from primeify.evaluate.calibrate import calibrate_thresholds
from primeify.teachers import pretrained


def exact_share(model, views):
    scenes = SyntheticScenes(2, views, 84, 112, seed=77)
    primeify.set_policy(model, "routed")
    counts = torch.zeros(3)
    with torch.no_grad():
        for i in range(2):
            model(scenes[i]["images"][None])
            counts += torch.tensor([[r[m] for m in ("mean", "surrogate", "exact")]
                                    for r in primeify.routing_report(model)]).float().sum(0)
    return float(counts[2] / counts.sum())


@pytest.mark.parametrize("saliency", ["relative", "absolute"])
def test_thresholds_calibrated_at_4_views_route_16_views(saliency):
    model = primeify.wrap(pretrained("pi3"), config={"saliency": saliency})
    scenes = SyntheticScenes(2, 4, 84, 112, seed=76)
    tau = calibrate_thresholds(model, lambda m, x: m(x), (scenes[i]["images"][None] for i in range(2)),
                               exact_fraction=0.1, mean_fraction=0.5)
    for layer in primeify.prime_layers(model).values():
        layer.set_thresholds(*tau)
    at_4, at_16 = exact_share(model, 4), exact_share(model, 16)
    if saliency == "relative":  # the stated band: within 0.05 to 0.2 at both lengths
        assert 0.05 <= at_4 <= 0.2 and 0.05 <= at_16 <= 0.2, (at_4, at_16)
    else:  # a softmax maximum falls with length: far fewer exact heads at 16 views
        assert at_16 < at_4 / 3, (at_4, at_16)
