"""SyntheticScenes: determinism, shapes, and geometry checked against independent projections."""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import DataLoader

from primeify.data import SyntheticScenes, collate, render, sample_scene
from primeify.data.synthetic import Scene

S, H, W = 4, 48, 64


def _sample(index: int = 0, seed: int = 0) -> dict:
    return SyntheticScenes(4, S, H, W, seed=seed)[index]


def _backproject(depth: torch.Tensor, K: torch.Tensor, E: torch.Tensor) -> torch.Tensor:
    """World points (H, W, 3) of one view, written independently of the renderer."""
    v, u = torch.meshgrid(torch.arange(depth.shape[0]).double(), torch.arange(depth.shape[1]).double(), indexing="ij")
    x_cam = torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)], -1) * depth[..., None]
    R, t = E[:, :3], E[:, 3]
    return (x_cam - t) @ R  # R^T (x - t), as rows


def _project(points: torch.Tensor, K: torch.Tensor, E: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel coordinates (N, 2) as (u, v) and z-depth (N,) of world points (N, 3) in one view."""
    x_cam = points @ E[:, :3].T + E[:, 3]
    uv = x_cam[:, :2] / x_cam[:, 2:] * K.diagonal()[:2] + K[:2, 2]
    return uv, x_cam[:, 2]


def _scene_of(index: int, seed: int = 0) -> Scene:
    """The Scene behind item ``index``, drawn as SyntheticScenes draws it."""
    state = int(np.random.SeedSequence([seed, index]).generate_state(1)[0])
    return sample_scene(torch.Generator().manual_seed(state))


def test_shapes_dtypes_ranges():
    x = _sample()
    assert x["images"].shape == (S, 3, H, W) and x["images"].dtype == torch.float32
    assert x["depth"].shape == (S, H, W) and x["world_points"].shape == (S, H, W, 3)
    assert x["valid"].shape == (S, H, W) and x["valid"].dtype == torch.bool
    assert x["intrinsics"].shape == (S, 3, 3) and x["extrinsics"].shape == (S, 3, 4)
    assert x["scene_id"] == "synthetic/0/0"
    assert 0 <= x["images"].min() and x["images"].max() <= 1
    assert x["valid"].float().mean() > 0.5
    assert (x["depth"][x["valid"]] > 0).all() and (x["depth"][~x["valid"]] == 0).all()
    R = x["extrinsics"][:, :, :3]
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3).expand(S, 3, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(S), atol=1e-5, rtol=0)
    K = x["intrinsics"][0]
    assert K[0, 1] == 0 and K[2, 2] == 1 and (K[0, 2], K[1, 2]) == (W / 2, H / 2)


def test_deterministic_by_seed_and_index():
    a = _sample(1)
    torch.manual_seed(123)  # the global RNG plays no part
    b = _sample(1)
    for key in ("images", "depth", "world_points", "valid", "intrinsics", "extrinsics"):
        assert torch.equal(a[key], b[key]), key
    assert not torch.allclose(a["images"], _sample(1, seed=1)["images"])
    assert not torch.allclose(a["images"], _sample(2)["images"])


def test_backprojected_depth_gives_world_points():
    x = _sample(2)
    for s in range(S):
        valid = x["valid"][s]
        points = _backproject(x["depth"][s].double(), x["intrinsics"][s].double(), x["extrinsics"][s].double())
        torch.testing.assert_close(points[valid].float(), x["world_points"][s][valid], atol=2e-4, rtol=1e-4)
        assert (x["world_points"][s][~valid] == 0).all()


def test_points_of_one_view_land_on_matching_depth_and_colour_in_another():
    x = _sample(3)
    K, E, depth = x["intrinsics"], x["extrinsics"], x["depth"]
    points = x["world_points"][0][x["valid"][0]]  # (N, 3)
    colours = x["images"][0].permute(1, 2, 0)[x["valid"][0]]  # (N, 3)
    uv, z = _project(points, K[1], E[1])
    pix = uv.round().long()
    inside = (z > 0) & (pix[:, 0] >= 0) & (pix[:, 0] < W) & (pix[:, 1] >= 0) & (pix[:, 1] < H)
    assert inside.float().mean() > 0.3  # the views overlap
    seen = depth[1][pix[inside, 1], pix[inside, 0]]
    # Rounding to the pixel grid moves a little along slanted surfaces; occlusions fail outright.
    assert ((seen - z[inside]).abs() < 0.03 * z[inside]).float().mean() > 0.8

    # Brute force on a few points: cast the exact ray from camera 1 through each one, with a 1x1
    # image whose principal point puts the projection at pixel (0, 0).
    scene = _scene_of(3)
    hits = 0
    for n in torch.nonzero(inside)[:: max(1, int(inside.sum()) // 12), 0][:12].tolist():
        K1 = K[1].clone()
        K1[:2, 2] -= uv[n]
        ray = render(scene, K1[None], E[1:2], 1, 1)
        if (ray["depth"][0, 0, 0] - z[n]).abs() < 1e-3 * z[n]:  # not occluded
            hits += 1
            torch.testing.assert_close(ray["world_points"][0, 0, 0], points[n], atol=2e-3, rtol=0)
            torch.testing.assert_close(ray["images"][0, :, 0, 0], colours[n], atol=2e-3, rtol=0)
        else:
            assert ray["depth"][0, 0, 0] < z[n]  # something nearer hides it
    assert hits >= 6


def test_camera_moves_and_images_are_textured():
    x = _sample(0)
    R, t = x["extrinsics"][:, :, :3], x["extrinsics"][:, :, 3:]
    centres = -(R.transpose(1, 2) @ t)[..., 0]  # (S, 3)
    assert ((centres[1:] - centres[:-1]).norm(dim=-1) > 0.02).all()
    assert not torch.allclose(R[0], R[-1], atol=1e-2)
    a, b = centres[0, [0, 2]], centres[-1, [0, 2]]  # the orbit about the y axis spans >= 20 degrees
    assert torch.rad2deg(torch.arccos(a @ b / (a.norm() * b.norm()))) > 10
    images = x["images"]
    assert (images.flatten(1).std(dim=1) > 0.05).all()
    assert (images[..., 1:] - images[..., :-1]).abs().mean() > 0.01  # edges, not smooth gradients
    assert not torch.equal(images[0], images[1])


def _camera(R: list[list[float]], centre: list[float], focal: float = 50.0, size: int = 8):
    R = torch.tensor(R, dtype=torch.float32)
    E = torch.cat([R, -(R @ torch.tensor(centre))[:, None]], dim=1)[None]
    K = torch.tensor([[focal, 0.0, size / 2], [0.0, focal, size / 2], [0.0, 0.0, 1.0]])[None]
    return K, E


def test_conventions_with_analytic_cameras():
    scene = sample_scene(torch.Generator().manual_seed(0))
    # Looking straight down from 1 m, image x along world +x and image y (down) along world +z:
    # the floor's z-depth is 1 everywhere, and the points follow the OpenCV axes.
    K, E = _camera([[1, 0, 0], [0, 0, 1], [0, -1, 0]], [2.6, 1.0, 0.0])
    out = render(scene, K, E, 8, 8)
    assert out["valid"].all()
    torch.testing.assert_close(out["depth"], torch.ones(1, 8, 8), atol=1e-5, rtol=0)
    p = out["world_points"][0]
    torch.testing.assert_close(p[..., 1], torch.zeros(8, 8), atol=1e-5, rtol=0)
    assert (p[:, 1:, 0] > p[:, :-1, 0]).all() and (p[1:, :, 2] > p[:-1, :, 2]).all()
    # Looking straight up through the open ceiling: sky, invalid, depth 0.
    K, E = _camera([[1, 0, 0], [0, 0, -1], [0, 1, 0]], [2.6, 1.0, 0.0])
    out = render(scene, K, E, 8, 8)
    assert not out["valid"].any() and (out["depth"] == 0).all() and (out["world_points"] == 0).all()
    assert (out["images"][0, 2] > out["images"][0, 0]).all()  # blue sky


def test_dataloader_batches():
    data = SyntheticScenes(3, 2, 16, 24, seed=5)
    batch = next(iter(DataLoader(data, batch_size=2, collate_fn=collate)))
    assert batch["images"].shape == (2, 2, 3, 16, 24) and batch["extrinsics"].shape == (2, 2, 3, 4)
    assert batch["scene_id"] == ["synthetic/5/0", "synthetic/5/1"]
    assert len(data) == 3 and torch.equal(data[-1]["images"], data[2]["images"])


def test_pan_turns_each_aim_about_the_vertical_and_the_whole_turn_is_the_drawn_one():
    from primeify.data.synthetic import sample_cameras

    def cameras(pan):
        _, E = sample_cameras(torch.Generator().manual_seed(5), 6, 28, 28, pan=pan)
        return -(E[:, :, :3].transpose(1, 2) @ E[:, :, 3:])[..., 0], E[:, 2, :3]  # centres, optical axes (S, 3)

    centres, axes = cameras((0.0, 0.0))
    panned_centres, panned = cameras((40.0, 40.0))
    assert_close = torch.testing.assert_close
    assert_close(panned_centres, centres)  # the same path: only where the cameras look changes
    assert_close(panned[:, 1], axes[:, 1])  # a turn about the vertical keeps each axis' tilt
    yaw = torch.rad2deg(torch.atan2(panned[:, 0], panned[:, 2]) - torch.atan2(axes[:, 0], axes[:, 2]))
    yaw = (yaw + 180) % 360 - 180  # (S,) each view's turn, in (-180, 180]
    assert abs(abs(float(yaw[-1] - yaw[0])) - 40.0) < 1e-3  # first to last view: the whole drawn turn
    assert (yaw.abs() <= 40.0 + 1e-3).all() and float(yaw.abs().max()) > 5.0
    default = SyntheticScenes(1, 3, 28, 28)[0]["extrinsics"]
    assert torch.equal(default, SyntheticScenes(1, 3, 28, 28, pan=(0, 0))[0]["extrinsics"])  # aims at the centre
    assert not torch.equal(default, SyntheticScenes(1, 3, 28, 28, pan=(20, 60))[0]["extrinsics"])


def test_shuffle_shows_the_same_views_of_the_same_scene_in_a_random_order():
    ordered = [SyntheticScenes(3, 6, 28, 28, seed=2)[i] for i in range(3)]
    shuffled = [SyntheticScenes(3, 6, 28, 28, seed=2, shuffle=True)[i] for i in range(3)]
    moved = 0
    for a, b in zip(ordered, shuffled):
        # each shuffled view is one of the ordered ones, found by its camera, and shows what that camera sees
        order = [int(((a["extrinsics"] - e).abs().amax(dim=(1, 2)) == 0).nonzero()) for e in b["extrinsics"]]
        assert sorted(order) == list(range(6))
        moved += order != list(range(6))
        for key in ("images", "depth", "world_points", "valid", "surface", "intrinsics"):
            torch.testing.assert_close(b[key], a[key][order], rtol=0, atol=1e-6)
    assert moved == 3
    assert torch.equal(shuffled[1]["images"], SyntheticScenes(3, 6, 28, 28, seed=2, shuffle=True)[1]["images"])


def test_surface_ids_say_what_each_pixel_sees():
    from primeify.data.synthetic import SURFACE_FLOOR, SURFACE_OBJECTS, SURFACE_WALLS

    x = SyntheticScenes(1, 3, 28, 28, seed=4)[0]
    scene = _scene_of(0, seed=4)
    surface, points, valid = x["surface"].long(), x["world_points"], x["valid"]
    assert x["surface"].dtype == torch.uint8 and surface.shape == valid.shape
    assert torch.equal(surface == 3, ~valid)  # the sky
    floor = surface == SURFACE_FLOOR
    walls = (surface[..., None] == torch.tensor(SURFACE_WALLS)).any(-1)
    objects = surface >= SURFACE_OBJECTS
    assert floor.any() and walls.any() and objects.any()
    assert torch.equal(floor | walls | objects, valid)
    assert (points[floor][:, 1].abs() < 1e-4).all()  # on the plane y = 0
    half = torch.stack([scene.room[0], scene.room[2]])  # a wall's point has |x| or |z| at the room's half extent
    assert ((points[walls][:, [0, 2]].abs() - half).abs().amin(-1) < 1e-4).all()
    inside = (points[objects][:, [0, 2]].abs() < half - 1e-3).all(-1) & (points[objects][:, 1] > 1e-4)
    assert inside.all()
