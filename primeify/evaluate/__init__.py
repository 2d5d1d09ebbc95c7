"""Evaluation metrics for multi-view reconstruction: camera pose, depth, point cloud, token fidelity."""

# The pose conversions live in primeify.geometry, which the adapters build on too; part of this package's API.
from ..geometry import (
    c2w_to_w2c,
    extri_intri_to_pose_encoding,
    mat_to_quat,
    pose_encoding_to_extri_intri,
    quat_to_mat,
    to_homogeneous,
)
from .metrics import (
    depth_metrics,
    median_scale,
    nearest_neighbor,
    nn_chunk_sizes,
    pointcloud_metrics,
    pose_auc,
    pose_metrics,
    relative_pose_errors,
    token_fidelity,
    umeyama,
    voxel_downsample,
)

__all__ = [
    "relative_pose_errors",
    "pose_auc",
    "pose_metrics",
    "median_scale",
    "depth_metrics",
    "umeyama",
    "nn_chunk_sizes",
    "nearest_neighbor",
    "voxel_downsample",
    "pointcloud_metrics",
    "token_fidelity",
    "quat_to_mat",
    "mat_to_quat",
    "pose_encoding_to_extri_intri",
    "extri_intri_to_pose_encoding",
    "c2w_to_w2c",
    "to_homogeneous",
]
