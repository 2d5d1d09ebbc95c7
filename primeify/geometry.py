"""Camera geometry in one convention, for the adapters, the evaluation and the teachers' losses: pose
conversions from each backbone's own output, and world points from depth and cameras.

The convention is VGGT's: world-to-camera extrinsics ``E = [R | t]`` (``x_cam = R x_world + t``) in
OpenCV axes (x right, y down, z forward), shape ``(..., 3, 4)``, and pinhole intrinsics ``K`` of shape
``(..., 3, 3)`` in pixels. Quaternions are scalar-last ``(x, y, z, w)``, the order VGGT's
``quat_to_mat`` reads.

* VGGT predicts a pose encoding ``(..., 9) = [t (3), q (4, xyzw), fov_h, fov_w]`` where ``t`` and
  ``q`` are the world-to-camera translation and rotation, and the fields of view are in radians.
* Pi3 predicts camera-to-world ``(..., 4, 4)`` poses in OpenCV axes; invert them.
* DA3 already predicts world-to-camera extrinsics and intrinsics, so it needs no converter.

Torch only, nothing else of primeify: the adapters, the evaluation and the teachers all build on it.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "quat_to_mat",
    "mat_to_quat",
    "pose_encoding_to_extri_intri",
    "extri_intri_to_pose_encoding",
    "c2w_to_w2c",
    "to_homogeneous",
    "points_from_depth",
]


def quat_to_mat(quat: Tensor) -> Tensor:
    """Rotation matrices from quaternions.

    Args:
        quat: ``(..., 4)`` quaternions in ``(x, y, z, w)`` order; normalised here, so any non-zero
            scale is accepted.

    Returns:
        ``(..., 3, 3)`` rotation matrices.
    """
    x, y, z, w = (quat / quat.norm(dim=-1, keepdim=True)).unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    )
    return torch.stack(rows, dim=-1).unflatten(-1, (3, 3))  # (..., 9) -> (..., 3, 3)


def mat_to_quat(rot: Tensor) -> Tensor:
    """Unit quaternions ``(x, y, z, w)`` with ``w >= 0`` from rotation matrices.

    Shepperd's method: each of the four components can seed the other three; the one of largest
    magnitude is used because dividing by it is best conditioned.

    Args:
        rot: ``(..., 3, 3)`` rotation matrices.

    Returns:
        ``(..., 4)`` quaternions.
    """
    m = rot.flatten(-2)  # (..., 3, 3) -> (..., 9), row-major
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m.unbind(-1)
    # 4 * (component)^2 along the diagonal combinations, clamped against rounding below zero.
    four_sq = torch.stack(
        [1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22, 1 + m00 + m11 + m22], dim=-1
    ).clamp_min(0)
    # Row k: 4 * c_k * (x, y, z, w), seeded by component k.
    cand = torch.stack(
        [
            torch.stack([four_sq[..., 0], m01 + m10, m02 + m20, m21 - m12], dim=-1),
            torch.stack([m01 + m10, four_sq[..., 1], m12 + m21, m02 - m20], dim=-1),
            torch.stack([m02 + m20, m12 + m21, four_sq[..., 2], m10 - m01], dim=-1),
            torch.stack([m21 - m12, m02 - m20, m10 - m01, four_sq[..., 3]], dim=-1),
        ],
        dim=-2,
    )  # (..., 4 seeds, 4 components)
    best = four_sq.argmax(dim=-1, keepdim=True)  # (..., 1)
    quat = cand.gather(-2, best[..., None].expand(*best.shape[:-1], 1, 4)).squeeze(-2)
    quat = quat / quat.norm(dim=-1, keepdim=True)
    return torch.where(quat[..., 3:] < 0, -quat, quat)  # q and -q are the same rotation


def pose_encoding_to_extri_intri(encoding: Tensor, image_size_hw: tuple[int, int]) -> tuple[Tensor, Tensor]:
    """VGGT pose encoding to world-to-camera extrinsics and intrinsics.

    Args:
        encoding: ``(..., 9)`` ``[t (3), q (4, xyzw), fov_h, fov_w]``, the world-to-camera
            translation and rotation and the fields of view in radians.
        image_size_hw: ``(H, W)`` in pixels of the images the encoding refers to.

    Returns:
        ``extrinsics (..., 3, 4)`` and ``intrinsics (..., 3, 3)`` with ``fx = (W/2) / tan(fov_w/2)``,
        ``fy = (H/2) / tan(fov_h/2)``, zero skew and the principal point at ``(W/2, H/2)``.
    """
    height, width = image_size_hw
    trans, quat, fov_h, fov_w = encoding[..., :3], encoding[..., 3:7], encoding[..., 7], encoding[..., 8]
    extrinsics = torch.cat([quat_to_mat(quat), trans[..., None]], dim=-1)
    intrinsics = encoding.new_zeros(*encoding.shape[:-1], 3, 3)
    intrinsics[..., 0, 0] = (width / 2) / torch.tan(fov_w / 2)
    intrinsics[..., 1, 1] = (height / 2) / torch.tan(fov_h / 2)
    intrinsics[..., 0, 2] = width / 2
    intrinsics[..., 1, 2] = height / 2
    intrinsics[..., 2, 2] = 1
    return extrinsics, intrinsics


def extri_intri_to_pose_encoding(extrinsics: Tensor, intrinsics: Tensor, image_size_hw: tuple[int, int]) -> Tensor:
    """Inverse of :func:`pose_encoding_to_extri_intri` (the principal point is not encoded).

    Args:
        extrinsics: ``(..., 3, 4)`` or ``(..., 4, 4)`` world-to-camera extrinsics.
        intrinsics: ``(..., 3, 3)`` pinhole intrinsics in pixels.
        image_size_hw: ``(H, W)`` in pixels.

    Returns:
        ``(..., 9)`` ``[t, q (xyzw), fov_h, fov_w]`` with ``fov = 2 atan((size/2) / focal)``.
    """
    height, width = image_size_hw
    fov_h = 2 * torch.atan((height / 2) / intrinsics[..., 1, 1])
    fov_w = 2 * torch.atan((width / 2) / intrinsics[..., 0, 0])
    quat = mat_to_quat(extrinsics[..., :3, :3])
    return torch.cat([extrinsics[..., :3, 3], quat, fov_h[..., None], fov_w[..., None]], dim=-1)


def c2w_to_w2c(c2w: Tensor) -> Tensor:
    """Invert rigid camera-to-world poses (Pi3's output) into world-to-camera extrinsics.

    Uses the closed form ``[R^T | -R^T t]``, exact for rotations and better conditioned than a
    general matrix inverse.

    Args:
        c2w: ``(..., 3, 4)`` or ``(..., 4, 4)`` camera-to-world poses.

    Returns:
        ``(..., 3, 4)`` world-to-camera extrinsics.
    """
    rot_t = c2w[..., :3, :3].transpose(-1, -2)
    return torch.cat([rot_t, -rot_t @ c2w[..., :3, 3:]], dim=-1)


def to_homogeneous(extrinsics: Tensor) -> Tensor:
    """``(..., 3, 4)`` or ``(..., 4, 4)`` rigid transforms as ``(..., 4, 4)`` with last row ``[0, 0, 0, 1]``."""
    bottom = torch.zeros_like(extrinsics[..., :1, :])
    bottom[..., 0, 3] = 1
    return torch.cat([extrinsics[..., :3, :], bottom], dim=-2)


def points_from_depth(depth: Tensor, intrinsics: Tensor, extrinsics: Tensor) -> Tensor:
    """World points from z-depth and cameras: each pixel's ray, scaled by its depth, carried into the world.

    Args:
        depth: ``(..., H, W)`` z-depth (along the optical axis, not along the ray).
        intrinsics: ``(..., 3, 3)`` pinhole intrinsics in pixels; pixel (row i, col j) is at ``(u, v) = (j, i)``.
        extrinsics: ``(..., 3, 4)`` or ``(..., 4, 4)`` world-to-camera extrinsics, OpenCV axes.

    Returns:
        ``(..., H, W, 3)`` world points in ``depth``'s dtype.
    """
    H, W = depth.shape[-2:]
    rows, cols = torch.meshgrid(torch.arange(H, device=depth.device, dtype=depth.dtype),
                                torch.arange(W, device=depth.device, dtype=depth.dtype), indexing="ij")
    pixels = torch.stack([cols, rows, torch.ones_like(rows)], dim=-1)  # (H, W, 3) as (u, v, 1)
    rays = pixels @ torch.linalg.inv(intrinsics.to(depth.dtype)).transpose(-1, -2).unsqueeze(-3)  # (..., H, W, 3)
    cam = rays * depth.unsqueeze(-1)  # camera-frame points
    R, t = extrinsics[..., :3, :3].to(depth.dtype), extrinsics[..., :3, 3].to(depth.dtype)
    # X_world = R^T (X_cam - t): (..., H, W, 3)
    return (cam - t[..., None, None, :]) @ R.unsqueeze(-3)
