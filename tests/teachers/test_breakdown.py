"""The depth-error breakdown (primeify/teachers/breakdown.py) against brute-force references."""

import torch

from primeify.cli import main
from primeify.evaluate.metrics import depth_metrics
from primeify.teachers.breakdown import depth_breakdown, patch_means


def _scene(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    depth = 1 + 4 * torch.rand(2, 8, 12, generator=g, dtype=torch.float64)
    valid = torch.rand(2, 8, 12, generator=g) > 0.2
    return depth, valid


def test_patch_means_is_the_mean_over_valid_pixels() -> None:
    values, valid = _scene()
    valid[0, :4, :4] = False  # a patch with no valid pixel
    got = patch_means(values, valid, 4)
    for s in range(2):
        for i in range(0, 8, 4):
            for j in range(0, 12, 4):
                v, m = values[s, i:i + 4, j:j + 4], valid[s, i:i + 4, j:j + 4]
                expected = v[m].mean() if m.any() else torch.tensor(0.0, dtype=v.dtype)
                torch.testing.assert_close(got[s, i:i + 4, j:j + 4], expected.expand(4, 4))


def test_breakdown_of_known_predictions() -> None:
    depth, valid = _scene()
    exact = depth_breakdown(3 * depth, depth, valid, 4)  # right up to the scale the alignment removes
    assert max(exact["model"], exact["true_patch_means"], exact["true_detail"]) < 1e-9
    blocky = patch_means(depth.log(), valid, 4).exp()  # the true patch means, no detail
    parts = depth_breakdown(blocky, depth, valid, 4)
    assert parts["true_detail"] < 1e-9
    expected = float(depth_metrics(blocky, depth, valid, align="sequence")["abs_rel"])
    assert abs(parts["model"] - expected) < 1e-9 and abs(parts["true_patch_means_only"] - expected) < 1e-9
    assert parts["model"] > 0.05


def test_show_prints_the_breakdown_of_the_shipped_teacher(capsys) -> None:
    assert main(["teacher", "show", "--backbone", "pi3", "--depth-breakdown", "--views", "2"]) == 0
    out = capsys.readouterr().out
    values = {line.split()[0]: float(line.split()[1]) for line in out.splitlines()[1:]}
    assert set(values) == {"model", "true_patch_means", "true_detail", "true_patch_means_only"}
    # the truth's patch means improve on the model's
    assert values["true_patch_means"] < values["model"]
