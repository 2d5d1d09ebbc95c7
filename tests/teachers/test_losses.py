"""Teacher losses: a perfect prediction scores zero, and each loss has the invariances it claims."""

import math

import pytest
import torch
from torch.testing import assert_close

from primeify.data.synthetic import SyntheticScenes
from primeify.geometry import (
    extri_intri_to_pose_encoding,
    mat_to_quat,
    pose_encoding_to_extri_intri,
    quat_to_mat,
    to_homogeneous,
)
from primeify.teachers.losses import normalise_scene, pi3_loss, vggt_loss

VGGT_WEIGHTS = {"camera": 1.0, "depth": 1.0, "points": 1.0, "gradient": 1.0, "conf_alpha": 0.2, "log_depth": False}
PI3_WEIGHTS = {"camera": 1.0, "points": 1.0, "conf": 0.1, "gradient": 1.0}


@pytest.fixture(scope="module")
def batch():
    scenes = SyntheticScenes(2, 3, 28, 42, seed=5)
    samples = [scenes[i] for i in range(2)]
    keys = ("images", "depth", "world_points", "valid", "intrinsics", "extrinsics")
    return {k: torch.stack([s[k] for s in samples]) for k in keys}


def test_normalised_scene_starts_at_the_first_camera_with_unit_mean_distance(batch):
    gt = normalise_scene(batch)
    assert_close(gt["extrinsics"][:, 0], torch.eye(3, 4).expand(2, 3, 4), atol=1e-5, rtol=0)
    valid = batch["valid"]
    for b in range(2):
        assert gt["points"][b][valid[b]].norm(dim=-1).mean().item() == pytest.approx(1.0, abs=1e-5)
    # the same points seen from each camera: local = R_i' X' + t_i', and depth is its z
    ext = gt["extrinsics"]
    local = torch.einsum("bsij,bshwj->bshwi", ext[..., :3], gt["points"]) + ext[:, :, None, None, :, 3]
    assert_close(local[valid], gt["local_points"][valid], atol=1e-4, rtol=0)
    assert_close(gt["local_points"][..., 2][valid], gt["depth"][valid], atol=1e-4, rtol=0)


def _perfect_vggt(batch, gt):
    pose = extri_intri_to_pose_encoding(gt["extrinsics"], batch["intrinsics"], (28, 42))
    ones = torch.ones_like(gt["depth"])
    return {**{f"pose_enc_list.{i}": pose for i in range(4)}, "pose_enc": pose, "depth": gt["depth"][..., None],
            "depth_conf": ones, "world_points": gt["points"], "world_points_conf": ones}


def test_vggt_loss_of_the_truth_is_zero_and_grows_with_an_error(batch):
    gt = normalise_scene(batch)
    perfect = _perfect_vggt(batch, gt)
    terms = vggt_loss(perfect, batch, VGGT_WEIGHTS)
    for key in ("camera", "depth", "points", "total"):
        assert terms[key].item() == pytest.approx(0.0, abs=1e-5), key  # conf 1: log c = 0
    worse = dict(perfect, depth=perfect["depth"] * 1.1)
    assert vggt_loss(worse, batch, VGGT_WEIGHTS)["depth"] > 0.01


def test_vggt_confidence_weighting_is_c_err_minus_alpha_log_c(batch):
    gt = normalise_scene(batch)
    out = dict(_perfect_vggt(batch, gt), depth_conf=torch.full_like(gt["depth"], math.e))
    # zero error everywhere: only -alpha * log(c) = -0.2 remains
    assert vggt_loss(out, batch, VGGT_WEIGHTS)["depth"].item() == pytest.approx(-0.2, abs=1e-5)


def _c2w(batch, gt):
    return torch.linalg.inv(to_homogeneous(gt["extrinsics"]))


def test_pi3_loss_is_blind_to_global_scale_and_frame(batch):
    gt = normalise_scene(batch)
    angle = torch.tensor(0.7)
    rot = torch.tensor([[angle.cos(), 0, angle.sin()], [0, 1, 0], [-angle.sin(), 0, angle.cos()]])
    frame = torch.eye(4)
    frame[:3, :3], frame[:3, 3] = rot, torch.tensor([0.3, -1.0, 2.0])
    c2w = frame @ _c2w(batch, gt)  # the same cameras in another world frame
    big = 1e3 * torch.ones(*gt["depth"].shape, 1)  # confident logits: "good" everywhere
    out = {"local_points": gt["local_points"], "camera_poses": c2w, "conf": big}
    terms = pi3_loss(out, batch, PI3_WEIGHTS)
    assert terms["camera"].item() == pytest.approx(0.0, abs=1e-5)
    assert terms["points"].item() == pytest.approx(0.0, abs=1e-5) and terms["conf"].item() < 1e-6
    scaled = dict(out, local_points=gt["local_points"] * 3.0)  # any scale fits ...
    assert pi3_loss(scaled, batch, PI3_WEIGHTS)["points"].item() == pytest.approx(0.1 * math.log(3.0) ** 2, rel=1e-3)
    # ... but for the small log-scale penalty (0.1 log^2 3), and translations are read at that scale
    assert pi3_loss(scaled, batch, PI3_WEIGHTS)["camera"].item() > 0.01


def test_losses_average_per_sample_so_a_split_batch_gives_the_same_loss(batch):
    gt = normalise_scene(batch)
    out = _perfect_vggt(batch, gt)
    out = {k: v * 1.05 + 0.01 for k, v in out.items()}
    whole = vggt_loss(out, batch, VGGT_WEIGHTS)["total"]
    halves = [vggt_loss({k: v[i:i + 1] for k, v in out.items()}, {k: v[i:i + 1] for k, v in batch.items()},
                        VGGT_WEIGHTS)["total"] for i in range(2)]
    assert_close(whole, (halves[0] + halves[1]) / 2, atol=1e-5, rtol=1e-5)


def test_log_depth_errors_are_relative_to_the_depth(batch):
    gt = normalise_scene(batch)
    out = _perfect_vggt(batch, gt)
    assert vggt_loss(out, batch, {**VGGT_WEIGHTS, "log_depth": True})["depth"].item() == pytest.approx(0.0, abs=1e-5)
    scaled = dict(out, depth=out["depth"] * 1.1)  # 10 % everywhere: log 1.1 at every valid pixel, no gradient
    loss = vggt_loss(scaled, batch, {**VGGT_WEIGHTS, "log_depth": True})["depth"].item()
    assert loss == pytest.approx(math.log(1.1), rel=1e-4)


def test_pi3_global_points_are_blind_to_the_frame_and_count_a_wrong_pose_at_every_pixel(batch):
    gt = normalise_scene(batch)
    frame = torch.eye(4)
    frame[:3, 3] = torch.tensor([0.5, 0.2, -1.0])
    c2w = frame @ _c2w(batch, gt)  # the true cameras in another world frame
    weights = {**PI3_WEIGHTS, "global_points": 1.0}
    c2w[..., :3, 3] *= 2.0  # ... at twice the truth's scale, as the points below: nothing is wrong
    out = {"local_points": gt["local_points"] * 2.0, "camera_poses": c2w, "conf": torch.zeros(*gt["depth"].shape, 1)}
    assert pi3_loss(out, batch, weights)["global_points"].item() == pytest.approx(0.0, abs=1e-5)
    moved = out["camera_poses"].clone()
    moved[:, 1, :3, 3] += torch.tensor([0.2, 0.0, 0.0])  # the second camera 0.2 off (0.1 at the truth's scale)
    got = pi3_loss(dict(out, camera_poses=moved), batch, weights)["global_points"]
    # brute force: only view 1's points move, each by 0.1 (the first camera looks along the world axes), relative to
    # its true depth
    expected = []
    for b in range(2):
        valid = batch["valid"][b]
        per_pixel = torch.zeros(valid.shape)
        per_pixel[1] = 0.1 / gt["depth"][b, 1].clamp_min(1e-3)
        expected.append(per_pixel[valid].mean())
    assert_close(got, torch.stack(expected).mean(), atol=1e-5, rtol=1e-4)


def _smooth_l1(x, beta=0.1):
    x = x.abs()
    return torch.where(x < beta, 0.5 * x * x / beta, x - 0.5 * beta)


def test_vggt_camera_pairs_score_every_ordered_pair_of_views(batch):
    gt = normalise_scene(batch)
    out = _perfect_vggt(batch, gt)
    weights = {**VGGT_WEIGHTS, "camera_pairs": 1.0}
    assert vggt_loss(out, batch, weights)["camera_pairs"].item() == pytest.approx(0.0, abs=1e-5)
    assert "camera_pairs" not in vggt_loss(out, batch, VGGT_WEIGHTS)  # off: not computed, not logged
    pose = out["pose_enc"].clone()
    angle = torch.tensor(0.2)  # view 1 turned by 0.2 rad about its y axis, its translation 0.3 off in x
    turn = torch.tensor([[angle.cos(), 0, angle.sin()], [0, 1, 0], [-angle.sin(), 0, angle.cos()]])
    pose[:, 1, 3:7] = mat_to_quat(turn @ quat_to_mat(pose[:, 1, 3:7]))
    pose[:, 1, 0] += 0.3
    got = vggt_loss(dict(out, **{"pose_enc_list.3": pose}), batch, weights)["camera_pairs"]
    # brute force in float64, pair by pair: world-to-camera matrices from the encodings, relative = w2c_i c2w_j
    def w2c(enc):
        ext, _ = pose_encoding_to_extri_intri(enc.double(), (28, 42))
        return to_homogeneous(ext)

    pred, true = w2c(pose), to_homogeneous(gt["extrinsics"].double())
    rot, trans = [], []
    for b in range(2):
        for i in range(3):
            for j in range(3):
                p, t = pred[b, i] @ torch.linalg.inv(pred[b, j]), true[b, i] @ torch.linalg.inv(true[b, j])
                rot.append((p[:3, :3] - t[:3, :3]).abs().mean())
                trans.append(_smooth_l1(p[:3, 3] - t[:3, 3]).mean())
    assert got.item() > 0.01
    assert_close(got.double(), torch.stack(rot).mean() + torch.stack(trans).mean(), atol=1e-5, rtol=1e-4)


def test_vggt_camera_rotation_weighs_the_quaternion_term_alone(batch):
    gt = normalise_scene(batch)
    out = _perfect_vggt(batch, gt)
    turned = out["pose_enc"].clone()
    turn = quat_to_mat(torch.tensor([0.0, math.sin(0.1), 0.0, math.cos(0.1)]))  # 11.5 degrees about y
    turned[:, 1, 3:7] = mat_to_quat(quat_to_mat(turned[:, 1, 3:7]) @ turn)
    shifted = turned.clone()
    shifted[:, 2, 0] += 0.3  # and view 2's translation 0.3 off in x
    gammas = sum(0.6 ** k for k in range(4))  # every refinement iteration carries the same error

    def camera(pose, rotation):
        weights = {**VGGT_WEIGHTS, "camera_rotation": rotation}
        return vggt_loss(dict(out, **{f"pose_enc_list.{i}": pose for i in range(4)}), batch, weights)["camera"].item()

    quaternion = (turned[..., 3:7] - out["pose_enc"][..., 3:7]).abs().mean().item()  # over (B, S, 4)
    translation = 0.3 * 2 / (2 * 3 * 3)  # 0.3 in one of the (B, S, 3) entries of each sample
    for rotation in (0.0, 1.0, 5.0):
        assert camera(turned, rotation) == pytest.approx(gammas * rotation * quaternion, rel=1e-4, abs=1e-6)
        assert camera(shifted, rotation) == pytest.approx(gammas * (rotation * quaternion + translation), rel=1e-4)
    assert camera(turned, 1.0) == pytest.approx(vggt_loss(dict(out, **{f"pose_enc_list.{i}": turned for i in range(4)}),
                                                          batch, VGGT_WEIGHTS)["camera"].item())  # 1: the default
