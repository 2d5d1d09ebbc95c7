"""Camera geometry against textbook formulas, round trips and rendered scenes."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import random_rotations, random_w2c, rot_axis_angle
from torch.testing import assert_close

import primeify.evaluate
from primeify import geometry
from primeify.data.synthetic import SyntheticScenes
from primeify.geometry import (
    c2w_to_w2c,
    extri_intri_to_pose_encoding,
    mat_to_quat,
    points_from_depth,
    pose_encoding_to_extri_intri,
    quat_to_mat,
    to_homogeneous,
)


def test_quaternion_order_is_xyzw():
    s = math.sqrt(0.5)
    rot = quat_to_mat(torch.tensor([0.0, 0.0, s, s], dtype=torch.float64))  # 90 degrees about z
    assert_close(rot, rot_axis_angle([0, 0, 1], 90.0))


def test_quaternion_round_trips_including_half_turns():
    gen = torch.Generator().manual_seed(5)
    half_turns = torch.stack([rot_axis_angle(axis, 180.0) for axis in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0])])
    rots = torch.cat([random_rotations(200, gen), half_turns])
    assert_close(quat_to_mat(mat_to_quat(rots)), rots)
    quats = torch.randn(200, 4, generator=gen, dtype=torch.float64)
    quats = quats / quats.norm(dim=-1, keepdim=True)
    quats = torch.where(quats[:, 3:] < 0, -quats, quats)
    assert_close(mat_to_quat(quat_to_mat(quats)), quats)


def test_pose_encoding_round_trip_and_focal_convention():
    gen = torch.Generator().manual_seed(6)
    height, width = 240, 320
    extrinsics = random_w2c(2 * 3, gen).reshape(2, 3, 3, 4)  # (B, S, 3, 4)
    intrinsics = torch.zeros(2, 3, 3, 3, dtype=torch.float64)
    intrinsics[..., 0, 0] = 200 + 100 * torch.rand(2, 3, generator=gen, dtype=torch.float64)
    intrinsics[..., 1, 1] = 200 + 100 * torch.rand(2, 3, generator=gen, dtype=torch.float64)
    intrinsics[..., 0, 2], intrinsics[..., 1, 2], intrinsics[..., 2, 2] = width / 2, height / 2, 1
    encoding = extri_intri_to_pose_encoding(extrinsics, intrinsics, (height, width))
    assert encoding.shape == (2, 3, 9)
    ext_back, int_back = pose_encoding_to_extri_intri(encoding, (height, width))
    assert_close(ext_back, extrinsics)
    assert_close(int_back, intrinsics)
    # fov_w = 90 degrees on a 100-pixel-wide image: fx = 50 / tan(45) = 50
    enc = torch.tensor([0, 0, 0, 0, 0, 0, 1, math.radians(60), math.radians(90)], dtype=torch.float64)
    _, k = pose_encoding_to_extri_intri(enc, (80, 100))
    assert k[0, 0].item() == pytest.approx(50.0) and k[1, 1].item() == pytest.approx(40 / math.tan(math.radians(30)))
    assert (k[0, 2].item(), k[1, 2].item()) == (50.0, 40.0)


def test_c2w_to_w2c_inverts_pi3_poses():
    gen = torch.Generator().manual_seed(7)
    c2w = to_homogeneous(random_w2c(4, gen))  # any rigid transforms serve as camera-to-world
    w2c = c2w_to_w2c(c2w)
    assert w2c.shape == (4, 3, 4)
    assert_close(to_homogeneous(w2c) @ c2w, torch.eye(4, dtype=torch.float64).expand(4, 4, 4))
    centre = c2w[:, :3, 3]  # the camera centre lands at the camera-frame origin
    centre_in_camera = (w2c[:, :, :3] @ centre[..., None]).squeeze(-1) + w2c[:, :, 3]
    assert_close(centre_in_camera, torch.zeros(4, 3, dtype=torch.float64))


def test_points_from_depth_reproduces_the_rendered_world_points():
    scene = SyntheticScenes(1, 3, 24, 32, seed=3)[0]
    points = points_from_depth(scene["depth"], scene["intrinsics"], scene["extrinsics"])
    valid = scene["valid"]
    assert_close(points[valid], scene["world_points"][valid], atol=1e-4, rtol=1e-4)


def test_the_evaluation_package_names_the_same_functions():
    for name in set(geometry.__all__) & set(primeify.evaluate.__all__):
        assert getattr(primeify.evaluate, name) is getattr(geometry, name)
