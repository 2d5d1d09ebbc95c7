"""The depth-error breakdown (primeify/teachers/breakdown.py) against brute-force references."""

import torch

from primeify.cli import main
from primeify.evaluate.metrics import depth_metrics
from primeify.teachers.breakdown import SURFACES, depth_breakdown, patch_means, surface_errors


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
    lines = capsys.readouterr().out.splitlines()
    values = {line.split()[0]: float(line.split()[1]) for line in lines[1:5]}
    assert set(values) == {"model", "true_patch_means", "true_detail", "true_patch_means_only"}
    assert lines[5].startswith("by surface") and [line.split()[0] for line in lines[6:]] == list(SURFACES)
    shares = [[float(v.rstrip("%")) for v in line.split()[1:]] for line in lines[6:]]
    assert abs(sum(row[0] for row in shares) - 100) < 0.2 and abs(sum(row[2] for row in shares) - 100) < 0.2
    # the pixel-weighted AbsRel of the surfaces is the pooled AbsRel, near the mean of the scenes' (the model's)
    pooled = sum(row[0] / 100 * row[1] for row in shares)
    assert abs(pooled - values["model"]) < 0.05
    # the truth's patch means improve on the model's
    assert values["true_patch_means"] < values["model"]


def test_surface_errors_of_a_prediction_wrong_on_the_objects_only() -> None:
    depth, valid = _scene(1)
    # the farthest fifth of the valid pixels are objects, the next fifth walls, the rest floor: scaling the objects'
    # depth keeps the median, so the alignment's scale stays 1
    rank = depth[valid].argsort().argsort().double() / valid.sum()
    surface = torch.zeros_like(depth, dtype=torch.uint8)
    surface[valid] = torch.where(rank >= 0.8, 7, torch.where(rank >= 0.6, 4, 2)).to(torch.uint8)
    surface[~valid] = 3
    objects = surface == 7
    pred = torch.where(objects, 1.2 * depth, depth)
    got = surface_errors(pred, depth, valid, surface)
    assert got["floor"] == (int((surface == 2).sum()), 0.0) and got["walls"] == (int((surface == 4).sum()), 0.0)
    n, err = got["objects"]
    assert n == int(objects.sum())
    torch.testing.assert_close(err / n, 0.2, rtol=1e-9, atol=0)
    expected = float(depth_metrics(pred, depth, valid, align="sequence")["abs_rel"])
    torch.testing.assert_close(err / sum(c for c, _ in got.values()), expected, rtol=1e-9, atol=0)
