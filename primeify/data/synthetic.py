"""Synthetic multi-view scenes with exact ground truth, ray cast on the CPU in torch.

A scene is a room without a ceiling (an axis-aligned box: floor and four walls) holding a few
spheres and yaw-rotated boxes. Every surface has its own procedural solid texture (sinusoids,
a checker and a per-surface palette, lit by a fixed directional light), a function of the world
point only, so a point looks the same from every view and features can be tracked across views.
A camera orbits the room's centre along a smooth, jittered arc, looking at the objects. The rays
of each view are cast at once (one vectorised pass per view); nothing is rasterised or approximated.

Conventions (the ones VGGT uses):

- World frame: right-handed, metres, y up; the floor is the plane y = 0, the room is centred on
  the y axis. (Only the camera frame's orientation matters to the models.)
- Camera frame: OpenCV, x right, y down, z forward.
- ``extrinsics`` (S, 3, 4) are world-to-camera [R | t]: X_cam = R @ X_world + t; the camera
  centre is -R^T t.
- ``intrinsics`` (S, 3, 3) are pinhole [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx = fy and
  (cx, cy) = (W / 2, H / 2). Pixel (i, j) (row i, column j) has image coordinates (u, v) = (j, i),
  as VGGT's depth unprojection takes them: X_cam = depth * K^-1 [u, v, 1]^T.
- ``depth`` (S, H, W) is z-depth in the camera frame (the z of X_cam, not the ray length), > 0
  where valid.
- ``world_points`` (S, H, W, 3): the world point each pixel sees.
- ``valid`` (S, H, W) bool: False where the ray leaves through the open ceiling and sees the sky;
  there ``depth`` and ``world_points`` are 0 and the image shows a sky gradient.
- ``surface`` (S, H, W) uint8: which surface each pixel sees (the floor, a wall, the sky, an object:
  ``SURFACE_FLOOR``, ``SURFACE_WALLS`` and ``SURFACE_OBJECTS`` name the ids), for scores per kind of surface.
- ``images`` (S, 3, H, W) float32 in [0, 1]; every other float is float32 as well.

Samples are deterministic: ``SyntheticScenes(..., seed)[i]`` draws from a torch.Generator seeded
from (seed, i) alone, never from the global RNG, so it is the same in every process and order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from ..errors import InputError

__all__ = ["Scene", "sample_scene", "sample_cameras", "render", "SyntheticScenes", "SURFACE_FLOOR", "SURFACE_WALLS",
           "SURFACE_OBJECTS"]

_WAVES = 4  # sinusoids per surface texture
_ROOM_FACES = 6  # surface ids 0..5: x-, x+, floor, ceiling (open: sky), z-, z+; then the spheres, then the boxes
# `render`'s ``surface`` ids of the floor and the walls, and the first object's (every id from it up is one)
SURFACE_FLOOR, SURFACE_WALLS, SURFACE_OBJECTS = 2, (0, 1, 4, 5), _ROOM_FACES


@dataclass
class Scene:
    """Geometry and textures of one scene (all float32; K surfaces = 6 room faces + spheres + boxes).

    Attributes:
        room: (3,) half extents in x and z, and the height in y (the room spans [-x, x] x [0, y] x [-z, z]).
        sphere_centers, sphere_radii: (Ks, 3), (Ks,).
        box_centers, box_halves, box_yaws: (Kb, 3), (Kb, 3), (Kb,) (yaw about the y axis, radians).
        wave_dirs, wave_freqs, wave_phases: (K, 4, 3) unit vectors, (K, 4) rad/m, (K, 4) rad.
        palette: (K, 3, 3) three RGB colours per surface.
        checker: (K,) checker cell size in metres; checker_offset (K, 3).
        light: (3,) unit direction towards the light.
    """

    room: Tensor
    sphere_centers: Tensor
    sphere_radii: Tensor
    box_centers: Tensor
    box_halves: Tensor
    box_yaws: Tensor
    wave_dirs: Tensor
    wave_freqs: Tensor
    wave_phases: Tensor
    palette: Tensor
    checker: Tensor
    checker_offset: Tensor
    light: Tensor


def _uniform(g: torch.Generator, low: float, high: float, *shape: int) -> Tensor:
    return low + (high - low) * torch.rand(shape, generator=g)


def _randint(g: torch.Generator, bounds: tuple[int, int]) -> int:
    return int(torch.randint(bounds[0], bounds[1] + 1, (1,), generator=g))


def sample_scene(g: torch.Generator, spheres: tuple[int, int] = (1, 3), boxes: tuple[int, int] = (1, 3)) -> Scene:
    """A random room with ``spheres`` and ``boxes`` (inclusive count ranges) near its centre.

    Objects stay within 1.75 m of the y axis and cameras (``sample_cameras``) at least 1.85 m
    away, so no camera is ever inside an object.
    """
    ks, kb = _randint(g, spheres), _randint(g, boxes)
    room = torch.stack([_uniform(g, 3.0, 5.0), _uniform(g, 2.5, 4.0), _uniform(g, 3.0, 5.0)]).flatten()

    def on_disk(n: int, radius: float) -> Tensor:  # (n, 2) points uniform on a disk
        r, a = radius * torch.rand(n, generator=g).sqrt(), _uniform(g, 0, 2 * math.pi, n)
        return torch.stack([r * a.cos(), r * a.sin()], dim=-1)

    radii = _uniform(g, 0.25, 0.6, ks)
    lift = torch.rand(ks, generator=g) * 0.8 * (torch.rand(ks, generator=g) < 0.5)  # half of them float
    xz = on_disk(ks, 1.0)
    sphere_centers = torch.stack([xz[:, 0], radii + lift, xz[:, 1]], dim=-1)
    halves = _uniform(g, 0.15, 0.5, kb, 3)
    xz = on_disk(kb, 1.0)
    box_centers = torch.stack([xz[:, 0], halves[:, 1], xz[:, 1]], dim=-1)  # resting on the floor

    k = _ROOM_FACES + ks + kb
    dirs = torch.randn(k, _WAVES, 3, generator=g)
    light = torch.stack([_uniform(g, -1, 1), _uniform(g, 1, 2), _uniform(g, -1, 1)]).flatten()
    return Scene(
        room=room, sphere_centers=sphere_centers, sphere_radii=radii,
        box_centers=box_centers, box_halves=halves, box_yaws=_uniform(g, 0, math.pi, kb),
        wave_dirs=dirs / dirs.norm(dim=-1, keepdim=True),
        wave_freqs=2 * math.pi / _uniform(g, 0.12, 0.8, k, _WAVES),  # wavelengths 12-80 cm
        wave_phases=_uniform(g, 0, 2 * math.pi, k, _WAVES),
        palette=_uniform(g, 0.05, 0.95, k, 3, 3),
        checker=_uniform(g, 0.2, 0.6, k), checker_offset=_uniform(g, 0, 1, k, 3),
        light=light / light.norm(),
    )


def _look_at(eye: Tensor, target: Tensor, roll: Tensor) -> Tensor:
    """World-to-camera rotations (S, 3, 3) of OpenCV cameras at ``eye`` (S, 3) looking at ``target``."""
    forward = target - eye
    forward = forward / forward.norm(dim=-1, keepdim=True)
    up = torch.tensor([0.0, 1.0, 0.0]).expand_as(forward)
    right = torch.linalg.cross(forward, up)  # y up and z forward: x = z cross up points right
    right = right / right.norm(dim=-1, keepdim=True)
    down = torch.linalg.cross(forward, right)
    # Roll about the optical axis: rotate the (right, down) pair in the image plane.
    c, s = roll.cos()[:, None], roll.sin()[:, None]
    right, down = c * right + s * down, c * down - s * right
    return torch.stack([right, down, forward], dim=1)  # rows: camera axes in world coordinates


def sample_cameras(g: torch.Generator, views: int, height: int, width: int,
                   fov: tuple[float, float] = (50.0, 75.0),
                   sweep: tuple[float, float] = (20.0, 90.0),
                   pan: tuple[float, float] = (0.0, 0.0)) -> tuple[Tensor, Tensor]:
    """Intrinsics (S, 3, 3) and world-to-camera extrinsics (S, 3, 4) along a jittered orbit.

    Args:
        views: number of cameras S.
        height, width: image size in pixels.
        fov: range of the horizontal field of view in degrees (one per sample).
        sweep: range of the arc the cameras cover about the room's centre, in degrees.
        pan: range of how far the aim turns over the sequence, in degrees (either way, about the vertical,
            from a start within that turn of the centre): the cameras also look past the objects, so that a
            rotation moves the image and not only the parallax between objects. (0, 0), the default: always
            at the centre, as the shipped teachers were trained.
    """
    hfov = math.radians(float(_uniform(g, *fov)))
    focal = 0.5 * width / math.tan(hfov / 2)
    intrinsics = torch.tensor([[focal, 0.0, width / 2], [0.0, focal, height / 2], [0.0, 0.0, 1.0]])

    step = math.radians(float(_uniform(g, *sweep))) / max(views - 1, 1)
    t = torch.arange(views, dtype=torch.float32)
    angle = _uniform(g, 0, 2 * math.pi) + step * (t + _uniform(g, -0.2, 0.2, views))
    radius = _uniform(g, 2.0, 2.4) + 0.15 * torch.sin(t * 0.7 + _uniform(g, 0, 6.3))
    y = _uniform(g, 0.6, 1.6) + 0.15 * torch.sin(t * 0.5 + _uniform(g, 0, 6.3))
    eye = torch.stack([radius * angle.cos(), y, radius * angle.sin()], dim=-1)  # (S, 3)
    target = (torch.tensor([0.0, 0.4, 0.0]) + 0.15 * torch.randn(1, 3, generator=g)
              + 0.05 * torch.randn(views, 3, generator=g))  # (S, 3): a shared aim, a little shake per view
    if pan[1] > 0:  # turn each view's aim about the vertical through its eye
        total = math.radians(float(_uniform(g, *pan))) * (1 if float(torch.rand((), generator=g)) < 0.5 else -1)
        yaw = total * (_uniform(g, -0.5, 0.5) + t / max(views - 1, 1) - 0.5)  # (S,)
        ahead = target - eye  # (S, 3)
        c, s_ = yaw.cos(), yaw.sin()
        target = eye + torch.stack([c * ahead[:, 0] + s_ * ahead[:, 2], ahead[:, 1], c * ahead[:, 2] - s_ * ahead[:, 0]], -1)
    rotation = _look_at(eye, target, roll=0.05 * torch.randn(views, generator=g))
    translation = -(rotation @ eye[:, :, None])  # (S, 3, 1): t = -R c
    return intrinsics.expand(views, 3, 3).clone(), torch.cat([rotation, translation], dim=-1)


def _rot_y(yaw: Tensor) -> Tensor:
    """Rotations (K, 3, 3) by ``yaw`` (K,) about the y axis."""
    c, s, z, o = yaw.cos(), yaw.sin(), torch.zeros_like(yaw), torch.ones_like(yaw)
    return torch.stack([c, z, s, z, o, z, -s, z, c], dim=-1).reshape(-1, 3, 3)


def _hit_spheres(o: Tensor, d: Tensor, centers: Tensor, radii: Tensor) -> Tensor:
    """Distances t (S, P, Ks) along rays o + t d to the spheres' near sides (inf on a miss).

    One origin per view, o (S, 1, 3), and P directions per view, d (S, P, 3).
    """
    oc = o - centers  # (S, Ks, 3): constant over a view's rays
    a = (d * d).sum(-1, keepdim=True)  # (S, P, 1)
    b = d @ oc.transpose(1, 2)  # (S, P, Ks)
    c = ((oc * oc).sum(-1) - radii**2)[:, None]  # (S, 1, Ks)
    disc = b * b - a * c
    t = (-b - disc.clamp(min=0).sqrt()) / a
    return torch.where((disc > 0) & (t > 0), t, torch.inf)


def _hit_boxes(o: Tensor, d: Tensor, centers: Tensor, halves: Tensor, yaws: Tensor) -> Tensor:
    """Entry distances t (S, P, Kb) into yaw-rotated boxes (slab method in each box's frame; inf on a miss)."""
    rot = _rot_y(yaws)  # (Kb, 3, 3) box to world
    ol = torch.einsum("kji,skj->ski", rot, o - centers)[:, None]  # (S, 1, Kb, 3): R^T (o - c)
    dl = (d @ rot.permute(1, 0, 2).reshape(3, -1)).unflatten(-1, (-1, 3))  # (S, P, Kb, 3): R^T d
    inv = 1 / torch.where(dl.abs() < 1e-9, 1e-9, dl)  # rays parallel to a slab: a huge finite t
    t1, t2 = (-halves - ol) * inv, (halves - ol) * inv
    near, far = torch.minimum(t1, t2).amax(-1), torch.maximum(t1, t2).amin(-1)
    return torch.where((near <= far) & (near > 0), near, torch.inf)


def _object_normals(scene: Scene, which: Tensor, points: Tensor, room_normal: Tensor) -> Tensor:
    """Unit normals (N, 3) at ``points`` (N, 3) on objects ``which`` (N,): 0 the room, then spheres, boxes."""
    ks, yaws = scene.sphere_radii.numel(), scene.box_yaws
    # One row per object: centre, 1 / radius (spheres) or half extents (boxes), cos and sin of the yaw.
    table = torch.cat([
        torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0]]),
        torch.cat([scene.sphere_centers, scene.sphere_radii[:, None].reciprocal().expand(-1, 3),
                   torch.ones(ks, 1), torch.zeros(ks, 1)], dim=1),
        torch.cat([scene.box_centers, scene.box_halves, yaws.cos()[:, None], yaws.sin()[:, None]], dim=1),
    ])
    row = table.index_select(0, which)  # (N, 8): one gather, not one per parameter
    p, c, s = points - row[:, :3], row[:, 6], row[:, 7]
    sphere = p * row[:, 3:6]
    local = torch.stack([c * p[:, 0] - s * p[:, 2], p[:, 1], s * p[:, 0] + c * p[:, 2]], dim=-1)  # R^T p
    axis = (local.abs() / row[:, 3:6]).argmax(-1, keepdim=True)  # the face the point lies on
    n = torch.zeros_like(local).scatter_(-1, axis, local.gather(-1, axis).sign())
    box = torch.stack([c * n[:, 0] + s * n[:, 2], n[:, 1], c * n[:, 2] - s * n[:, 0]], dim=-1)  # R n
    return torch.where((which == 0)[:, None], room_normal, torch.where((which <= ks)[:, None], sphere, box))


def _texture(scene: Scene, surface: Tensor, points: Tensor, normals: Tensor) -> Tensor:
    """Colours (N, 3) of world ``points`` (N, 3) on surfaces ``surface`` (N,): a solid texture, lit."""
    table = torch.cat([(scene.wave_dirs * scene.wave_freqs[..., None]).flatten(1), scene.wave_phases,
                       scene.palette.flatten(1), scene.checker_offset, scene.checker[:, None]], dim=1)  # (K, 29)
    row = table.index_select(0, surface)  # (N, 29)
    waves = torch.sin((points[:, None] * row[:, :12].view(-1, _WAVES, 3)).sum(-1) + row[:, 12:16])  # (N, 4)
    palette = row[:, 16:25].view(-1, 3, 3)  # (N, colour, RGB)
    mix = torch.sigmoid(2.0 * (waves[:, 0] + waves[:, 1]))[:, None]
    colour = torch.lerp(palette[:, 0], palette[:, 1], mix)
    colour = torch.lerp(colour, palette[:, 2], (0.6 * (waves[:, 2] * waves[:, 3]).clamp(min=0))[:, None])
    cell = torch.floor((points + row[:, 25:28]) / row[:, 28:29])
    colour = colour * torch.where(cell.sum(-1) % 2 == 0, 1.0, 0.7)[:, None]
    shade = 0.45 + 0.55 * (normals @ scene.light).clamp(min=0)
    return colour * shade[:, None]


def _cast(scene: Scene, o: Tensor, d: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Colour (N, 3), z-depth (N,), world point (N, 3), validity (N,) and surface id (N,) of rays from o (S, 1, 3)
    along d (S, P, 3).

    ``d`` has camera z = 1, so the hit distance along it is the z-depth; N = S * P.
    """
    # The room, seen from inside: each ray leaves through the nearest of the walls it heads for.
    lo = torch.stack([-scene.room[0], torch.zeros(()), -scene.room[2]])
    t_axes = torch.where(d.abs() < 1e-9, torch.inf, (torch.where(d > 0, scene.room, lo) - o) / d)  # parallel: never
    t_room, axis = t_axes.clamp(min=0).min(dim=-1)  # (S, P)
    t_all = torch.cat([t_room[..., None], _hit_spheres(o, d, scene.sphere_centers, scene.sphere_radii),
                       _hit_boxes(o, d, scene.box_centers, scene.box_halves, scene.box_yaws)], dim=-1)
    depth, which = t_all.min(dim=-1)  # (S, P): 0 the room, then spheres, then boxes

    S, P = depth.shape
    d, depth, which, axis = d.reshape(-1, 3), depth.reshape(-1), which.reshape(-1), axis.reshape(-1, 1)
    points = o.expand(S, P, 3).reshape(-1, 3) + depth[:, None] * d  # (N, 3)
    heading = d.gather(-1, axis)  # the ray's component along the axis of the wall it meets
    face = 2 * axis[:, 0] + (heading[:, 0] > 0).long()  # 0..5, as _ROOM_FACES
    room_normal = torch.zeros_like(d).scatter_(-1, axis, -heading.sign())  # walls face inwards
    normal = _object_normals(scene, which, points, room_normal)
    surface = torch.where(which == 0, face, which + _ROOM_FACES - 1)

    valid = surface != 3  # the open ceiling
    colour = _texture(scene, surface, points, normal)
    up = (d[:, 1] / d.norm(dim=-1)).clamp(0, 1)[:, None]
    sky = torch.lerp(torch.tensor([0.78, 0.86, 0.95]), torch.tensor([0.35, 0.55, 0.9]), up)
    colour = torch.where(valid[:, None], colour, sky).clamp(0, 1)
    return colour, torch.where(valid, depth, 0.0), torch.where(valid[:, None], points, 0.0), valid, surface


@torch.no_grad()
def render(scene: Scene, intrinsics: Tensor, extrinsics: Tensor, height: int, width: int) -> dict[str, Tensor]:
    """Ray cast ``scene`` from S cameras; the module docstring gives the conventions.

    Args:
        intrinsics: (S, 3, 3) pinhole matrices.
        extrinsics: (S, 3, 4) world-to-camera [R | t], OpenCV camera axes.
        height, width: image size H, W.

    Returns:
        ``images`` (S, 3, H, W), ``depth`` (S, H, W), ``world_points`` (S, H, W, 3), ``valid`` (S, H, W) and
        ``surface`` (S, H, W) uint8, what each pixel sees: `SURFACE_FLOOR`, one of `SURFACE_WALLS`, 3 for the sky,
        `SURFACE_OBJECTS` and up an object.
    """
    S = extrinsics.shape[0]
    R, t = extrinsics[:, :, :3].float(), extrinsics[:, :, 3:].float()
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float32), torch.arange(width, dtype=torch.float32),
                          indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], dim=-1).reshape(1, -1, 3)  # (1, P, 3), P = H * W
    d = pix @ (torch.linalg.inv(intrinsics.float()).transpose(1, 2) @ R)  # (S, P, 3): rows R^T K^-1 [u, v, 1]
    o = -(R.transpose(1, 2) @ t).transpose(1, 2)  # (S, 1, 3) camera centres
    # One view at a time keeps the intermediates in cache: about 1.5x faster than all views at once.
    per_view = [_cast(scene, o[i:i + 1], d[i:i + 1]) for i in range(S)]
    colour, depth, points, valid, surface = (torch.cat(x) for x in zip(*per_view))
    return {
        "images": colour.reshape(S, height, width, 3).permute(0, 3, 1, 2).contiguous(),  # (S, 3, H, W)
        "depth": depth.reshape(S, height, width),
        "world_points": points.reshape(S, height, width, 3),
        "valid": valid.reshape(S, height, width),
        "surface": surface.reshape(S, height, width).to(torch.uint8),
    }


class SyntheticScenes(Dataset):
    """``num_scenes`` random scenes, each seen by ``views`` cameras; item i depends only on (seed, i).

    Args:
        num_scenes: the dataset's length.
        views: frames per sample S.
        height, width: image size H, W.
        seed: base seed (>= 0); item i renders from a generator seeded with (seed, i).
        fov, sweep, pan: ranges in degrees, see ``sample_cameras``.
        spheres, boxes: inclusive ranges of the object counts, see ``sample_scene``.
        shuffle: the views in a random order along the arc instead of the orbit's (the first view, VGGT's
            reference, then sits anywhere on it, as upstream's training samples frames around an anchor).

    Items are dicts: ``images``, ``depth``, ``world_points``, ``valid``, ``surface`` (see ``render``),
    ``intrinsics`` (S, 3, 3), ``extrinsics`` (S, 3, 4) and ``scene_id`` ("synthetic/<seed>/<i>").
    """

    def __init__(self, num_scenes: int, views: int, height: int, width: int, seed: int = 0, *,
                 fov: tuple[float, float] = (50.0, 75.0), sweep: tuple[float, float] = (20.0, 90.0),
                 pan: tuple[float, float] = (0.0, 0.0), spheres: tuple[int, int] = (1, 3),
                 boxes: tuple[int, int] = (1, 3), shuffle: bool = False) -> None:
        if num_scenes < 1 or views < 1 or height < 1 or width < 1:
            raise InputError(f"num_scenes, views, height and width must be >= 1, "
                             f"got {num_scenes}, {views}, {height}, {width}")
        self.num_scenes, self.views, self.height, self.width, self.seed = num_scenes, views, height, width, seed
        self.fov, self.sweep, self.pan, self.spheres, self.boxes = fov, sweep, pan, spheres, boxes
        self.shuffle = shuffle

    def __len__(self) -> int:
        return self.num_scenes

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not -self.num_scenes <= index < self.num_scenes:
            raise IndexError(f"scene {index} out of range for {self.num_scenes} scenes")
        index %= self.num_scenes
        # SeedSequence mixes (seed, index) into well-spread state: nearby pairs give unrelated streams.
        state = int(np.random.SeedSequence([self.seed, index]).generate_state(1)[0])
        g = torch.Generator().manual_seed(state)
        scene = sample_scene(g, self.spheres, self.boxes)
        intrinsics, extrinsics = sample_cameras(g, self.views, self.height, self.width, self.fov, self.sweep,
                                                self.pan)
        if self.shuffle:
            extrinsics = extrinsics[torch.randperm(self.views, generator=g)]
        out: dict[str, Any] = dict(render(scene, intrinsics, extrinsics, self.height, self.width))
        out.update(intrinsics=intrinsics, extrinsics=extrinsics, scene_id=f"synthetic/{self.seed}/{index}")
        return out
