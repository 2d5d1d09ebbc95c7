"""Metrics against hand-computed values, textbook formulas and brute force."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from helpers import random_rotations, random_w2c, rot_axis_angle

from primeify.evaluate import (
    depth_metrics,
    median_scale,
    nearest_neighbor,
    nn_chunk_sizes,
    pointcloud_metrics,
    pose_auc,
    pose_metrics,
    relative_pose_errors,
    to_homogeneous,
    token_fidelity,
    umeyama,
    voxel_downsample,
)

# ---------------------------------------------------------------- poses


def test_identity_prediction_is_perfect():
    gt = random_w2c(6, torch.Generator().manual_seed(0))
    rot_err, trans_err = relative_pose_errors(gt, gt)
    assert rot_err.shape == (15,) and rot_err.abs().max() < 1e-6 and trans_err.abs().max() < 1e-6
    for value in pose_metrics(gt, gt, thresholds=(5, 30)).values():
        assert value.item() == 1.0


def test_global_similarity_of_predictions_changes_nothing():
    gen = torch.Generator().manual_seed(1)
    gt = random_w2c(5, gen)
    q, s, u = random_rotations(1, gen)[0], 2.7, torch.randn(3, generator=gen, dtype=torch.float64)
    rot = gt[:, :, :3] @ q.T  # world x' = s q x + u  =>  R' = R q^T, t' = s t - R q^T u
    pred = torch.cat([rot, (s * gt[:, :, 3] - rot @ u)[..., None]], -1)
    rot_err, trans_err = relative_pose_errors(pred, gt)
    assert rot_err.max() < 1e-6 and trans_err.max() < 1e-6


def test_rotating_one_camera_by_10_degrees():
    gen = torch.Generator().manual_seed(2)
    gt = random_w2c(4, gen)
    pred = gt.clone()
    pred[0] = rot_axis_angle([0, 0, 1], 10.0) @ gt[0]  # turn camera 0 about its own centre
    rot_err, _ = relative_pose_errors(pred, gt)
    # pairs (0,1), (0,2), (0,3) hold camera 0; (1,2), (1,3), (2,3) do not
    torch.testing.assert_close(rot_err, torch.tensor([10.0, 10, 10, 0, 0, 0], dtype=torch.float64), atol=1e-6, rtol=0)
    metrics = pose_metrics(pred, gt, thresholds=(5, 15))
    assert metrics["rra@5"].item() == 0.5 and metrics["rra@15"].item() == 1.0


@pytest.mark.parametrize("pred_deg, expected", [(25.0, 25.0), (120.0, 60.0), (180.0, 0.0), (90.0, 90.0)])
def test_translation_angle_known_and_sign_ambiguity(pred_deg, expected):
    eye = torch.eye(3, dtype=torch.float64).expand(2, 3, 3)
    centres_gt = torch.tensor([[0.0, 0, 0], [1, 0, 0]], dtype=torch.float64)
    a = math.radians(pred_deg)
    centres_pred = torch.tensor([[0.0, 0, 0], [2 * math.cos(a), 2 * math.sin(a), 0]], dtype=torch.float64)
    gt = torch.cat([eye, -centres_gt[..., None]], -1)  # t = -R c with R = I
    pred = torch.cat([eye, -centres_pred[..., None]], -1)
    rot_err, trans_err = relative_pose_errors(pred, gt)
    assert rot_err.item() == pytest.approx(0.0, abs=1e-9)
    assert trans_err.item() == pytest.approx(expected, abs=1e-9)


def test_homogeneous_and_batched_inputs_agree():
    gen = torch.Generator().manual_seed(3)
    gt, pred = random_w2c(5, gen), random_w2c(5, gen)
    single = relative_pose_errors(pred, gt)
    homogeneous = relative_pose_errors(to_homogeneous(pred), to_homogeneous(gt))
    batched = relative_pose_errors(torch.stack([pred, gt]), torch.stack([gt, gt]))
    for a, b in zip(single, homogeneous):
        torch.testing.assert_close(a, b)
    torch.testing.assert_close(batched[0][0], single[0])
    assert batched[0][1].abs().max() < 1e-6


def test_auc_hand_computed_and_matches_vggt_histogram():
    rot = torch.tensor([0.5, 2.5, 10.0, 40.0])
    trans = torch.tensor([0.0, 3.5, 5.0, 0.0])
    # max errors 0.5, 3.5, 10, 40 lie under 30, 27, 20 and 0 of the thresholds 1..30
    assert pose_auc(rot, trans).item() == pytest.approx(77 / 120, abs=1e-12)
    gen = torch.Generator().manual_seed(4)
    rot, trans = torch.rand(1000, generator=gen) * 45, torch.rand(1000, generator=gen) * 45
    hist, _ = np.histogram(np.maximum(rot.numpy(), trans.numpy()), bins=np.arange(31))
    assert pose_auc(rot, trans).item() == pytest.approx(np.mean(np.cumsum(hist / 1000)), abs=1e-12)


# ---------------------------------------------------------------- depth


def test_depth_hand_computed_without_alignment():
    gt = torch.tensor([1.0, 2.0, 4.0, 0.0, 3.0]).reshape(1, 1, 5)
    pred = torch.tensor([1.0, 2.0, 2.0, 5.0, -3.0]).reshape(1, 1, 5)
    mask = torch.tensor([True, True, True, True, False]).reshape(1, 1, 5)
    out = depth_metrics(pred, gt, mask, align=None)
    assert out["abs_rel"].item() == pytest.approx(0.5 / 3)  # |2 - 4| / 4 on 3 valid pixels
    assert out["delta"].item() == pytest.approx(2 / 3)
    neg = depth_metrics(-gt[..., :3], gt[..., :3], align=None)  # ratio -1: outside 1/1.25 < r < 1.25
    assert neg["delta"].item() == 0.0


def test_median_matches_numpy_for_even_and_odd_counts():
    gen = torch.Generator().manual_seed(8)
    pred = torch.rand(2, 3, 4, 5, generator=gen, dtype=torch.float64) + 0.1
    gt = torch.rand(2, 3, 4, 5, generator=gen, dtype=torch.float64) + 0.1
    valid = torch.rand(2, 3, 4, 5, generator=gen) > 0.3
    frame = median_scale(pred, gt, valid, "frame")
    seq = median_scale(pred, gt, valid, "sequence")
    assert frame.shape == (2, 3, 1, 1) and seq.shape == (2, 1, 1, 1)
    for b in range(2):
        p, g, v = pred[b].numpy(), gt[b].numpy(), valid[b].numpy()
        assert seq[b].item() == pytest.approx(np.median(g[v]) / np.median(p[v]))
        for s in range(3):
            assert frame[b, s].item() == pytest.approx(np.median(g[s][v[s]]) / np.median(p[s][v[s]]))


def test_depth_alignment_gives_scale_invariance():
    gen = torch.Generator().manual_seed(9)
    gt = torch.rand(3, 8, 8, generator=gen, dtype=torch.float64) + 0.5
    noisy = gt * (1 + 0.2 * torch.randn(3, 8, 8, generator=gen, dtype=torch.float64))
    per_frame = torch.tensor([0.5, 2.0, 7.0], dtype=torch.float64)[:, None, None]
    perfect = depth_metrics(gt * per_frame, gt, align="frame")
    assert perfect["abs_rel"].item() < 1e-12 and perfect["delta"].item() == 1.0
    assert depth_metrics(gt * per_frame, gt, align="sequence")["abs_rel"].item() > 0.1  # one scale cannot fit three
    for align in ("frame", "sequence"):
        base = depth_metrics(noisy, gt, align=align)
        scaled = depth_metrics(noisy * 13.0, gt, align=align)
        assert scaled["abs_rel"].item() == pytest.approx(base["abs_rel"].item())
        assert scaled["delta"].item() == base["delta"].item()


# ---------------------------------------------------------------- point clouds


def test_umeyama_recovers_similarity_and_ignores_masked_outliers():
    gen = torch.Generator().manual_seed(10)
    src = torch.randn(2, 100, 3, generator=gen, dtype=torch.float64)
    rot = random_rotations(2, gen)
    scale = torch.tensor([0.3, 4.0], dtype=torch.float64)
    trans = torch.randn(2, 3, generator=gen, dtype=torch.float64)
    dst = scale[:, None, None] * src @ rot.transpose(-1, -2) + trans[:, None]
    dst[:, :10] += 50  # corrupted correspondences, masked out below
    weights = torch.ones(2, 100, dtype=torch.bool)
    weights[:, :10] = False
    s, r, t = umeyama(src, dst, weights)
    torch.testing.assert_close(s, scale)
    torch.testing.assert_close(r, rot)
    torch.testing.assert_close(t, trans)
    _, mirror_rot, _ = umeyama(src[0], src[0] * torch.tensor([-1.0, 1, 1], dtype=torch.float64))
    assert torch.linalg.det(mirror_rot).item() == pytest.approx(1.0)  # a rotation, never a reflection


@pytest.mark.parametrize("offset", [0.0, 30.0])  # overlapping clouds, and far apart (no pruning possible)
def test_chunked_search_equals_brute_force(offset):
    gen = torch.Generator().manual_seed(11)
    query = torch.randn(3000, 3, generator=gen, dtype=torch.float64)
    ref = torch.randn(2000, 3, generator=gen, dtype=torch.float64) + offset
    brute = torch.cdist(query, ref, compute_mode="donot_use_mm_for_euclid_dist").min(dim=1)
    dist, index = nearest_neighbor(query, ref, budget_bytes=2**16)  # 64 KiB: dozens of chunks each way
    assert nn_chunk_sizes(3000, 2000, 2**16) == (64, 64)
    torch.testing.assert_close(dist, brute.values, atol=1e-12, rtol=0)
    assert torch.equal(index, brute.indices)


def test_chunk_arithmetic_bounds_a_million_by_million_search():
    budget = 256 * 2**20
    q_chunk, r_chunk = nn_chunk_sizes(10**6, 10**6, budget, itemsize=8, max_chunk=10**9)
    assert 2 * q_chunk * r_chunk * 8 <= budget and q_chunk == r_chunk == 4096
    assert math.ceil(10**6 / q_chunk) * math.ceil(10**6 / r_chunk) == 245 * 245  # blocks in the worst case
    assert nn_chunk_sizes(10**6, 10**6, budget) == (1024, 1024)  # default cap
    assert nn_chunk_sizes(10, 10**6, budget) == (10, 1024)
    assert nn_chunk_sizes(5, 7, 1) == (1, 1)


def test_large_search_is_exact():
    gen = torch.Generator().manual_seed(12)
    n = 50_000

    def surface() -> torch.Tensor:  # a depth-map-like 2D surface in 3D
        uv = torch.rand(n, 2, generator=gen, dtype=torch.float64) * 6
        return torch.cat([uv, (torch.sin(uv[:, :1]) * torch.cos(uv[:, 1:]))], -1)

    query, ref = surface(), surface()
    dist, index = nearest_neighbor(query, ref)
    probe = torch.randperm(n, generator=gen)[:2000]
    brute = torch.cdist(query[probe], ref, compute_mode="donot_use_mm_for_euclid_dist").min(dim=1)
    torch.testing.assert_close(dist[probe], brute.values, atol=1e-12, rtol=0)
    assert torch.equal(index[probe], brute.indices)


def _grid(n: int = 6) -> torch.Tensor:
    axis = torch.arange(n, dtype=torch.float64)
    return torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1)  # (n, n, n, 3) as (S, H, W, 3)


def test_chamfer_of_itself_zero_and_of_shifted_grid_the_shift():
    grid = _grid()
    same = pointcloud_metrics(grid, grid)
    assert max(v.item() for v in same.values()) < 1e-9
    shifted = pointcloud_metrics(grid + torch.tensor([0.3, 0, 0], dtype=torch.float64), grid, align=False)
    expected = {"acc": 0.3, "comp": 0.3, "acc_median": 0.3, "comp_median": 0.3, "cd": 0.6}
    assert set(shifted) == set(expected)  # the paper's CD is acc + comp; no ambiguous "chamfer"
    for key, value in expected.items():
        assert shifted[key].item() == pytest.approx(value, abs=1e-12)


def test_icp_refines_an_alignment_that_pixel_correspondences_get_slightly_wrong():
    axis = torch.linspace(0, 3, 30, dtype=torch.float64)
    y, x = torch.meshgrid(axis, axis, indexing="ij")
    gt = torch.stack([x, y, 0.3 * torch.sin(x) * torch.cos(y)], dim=-1)[None]  # (1, 30, 30, 3) a smooth surface
    pred = gt.clone()
    pred[:, :, 0::2], pred[:, :, 1::2] = gt[:, :, 1::2], gt[:, :, 0::2]  # neighbouring columns swapped: same cloud
    coarse, refined = pointcloud_metrics(pred, gt), pointcloud_metrics(pred, gt, icp=3)
    assert coarse["acc_median"] > 1e-3  # the swapped pairs shrink the similarity fit
    assert refined["acc_median"] < 1e-9 and refined["cd"] < 1e-9


def test_pointcloud_alignment_undoes_a_similarity_and_respects_mask():
    gen = torch.Generator().manual_seed(13)
    gt = _grid() + 0.1 * torch.randn(6, 6, 6, 3, generator=gen, dtype=torch.float64)
    rot = random_rotations(1, gen)[0]
    pred = 2.5 * gt @ rot.T + 7.0
    mask = torch.ones(6, 6, 6, dtype=torch.bool)
    pred[0, 0, 0] = math.nan  # invalid pixels are dropped, not propagated
    pred[1, 1, 1] = 1e3
    mask[1, 1, 1] = False
    out = pointcloud_metrics(pred, gt, mask)  # the far outlier would wreck the fit were it kept
    assert max(v.item() for v in out.values()) < 1e-9


def test_voxel_downsample_centroids():
    points = torch.tensor([[0.1, 0.1, 0.1], [0.3, 0.5, 0.9], [1.5, 0.2, 0.2], [-0.5, 0.0, 0.0]])
    out = voxel_downsample(points, 1.0)
    expected = torch.tensor([[-0.5, 0.0, 0.0], [0.2, 0.3, 0.5], [1.5, 0.2, 0.2]])  # lexicographic voxel order
    torch.testing.assert_close(out, expected)


# ---------------------------------------------------------------- token fidelity


def test_token_fidelity_known_values_and_chunking():
    gen = torch.Generator().manual_seed(14)
    ref = torch.randn(2, 50, 8, generator=gen)
    assert token_fidelity(ref, ref) == {"cosine": pytest.approx(1.0), "rel_error": 0.0}
    doubled = token_fidelity(2 * ref, ref)
    assert doubled["cosine"].item() == pytest.approx(1.0) and doubled["rel_error"].item() == pytest.approx(1.0)
    a = torch.tensor([[1.0, 0.0], [1.0, 1.0]])
    b = torch.tensor([[0.0, 1.0], [1.0, 1.0]])
    out = token_fidelity(a, b)  # cosines 0 and 1; ||a - b|| = sqrt(2), ||b|| = sqrt(3)
    assert out["cosine"].item() == pytest.approx(0.5) and out["rel_error"].item() == pytest.approx(math.sqrt(2 / 3))
    noisy = ref + 0.1 * torch.randn(2, 50, 8, generator=gen)
    whole, stepped = token_fidelity(noisy, ref), token_fidelity(noisy, ref, rows_per_step=7)
    for key in whole:
        assert whole[key].item() == pytest.approx(stepped[key].item(), rel=1e-12)
    with pytest.raises(ValueError):
        token_fidelity(ref, ref[:, :10])
