"""Geometry losses for training the teachers, in the spirit of the upstream training code.

VGGT (facebookresearch/vggt, ``training/loss.py``): the scene is expressed in the first camera's
frame and scaled so that the mean distance of its points to that camera is 1. Camera loss: L1 on the
pose encoding (translation, quaternion, field of view) of every refinement iteration, later ones
weighted more (gamma 0.6), the quaternion's term weighted by ``camera_rotation`` (upstream's
``weight_rot``); optionally (``camera_pairs``, Pi3's form) also the relative poses of all ordered pairs of
views from the last iteration, which is what the pose metrics score. Depth and world points: confidence-weighted regression
``c * |err| - alpha * log c`` plus the same weighting on the error's spatial gradient, at two scales
(``log_depth``: the depth error in log depth, i.e. relative).

Pi3 (yyfz/Pi3): no reference frame and no scale. Local (camera-frame) points are compared after the
least-squares scale that best aligns them to the normalised ground truth, with errors divided by the
true depth (near and far pixels count alike), a gradient term, and a small penalty on the log of
that scale (the cameras' translations are read at it, so it must not drift); the confidence is trained with a
binary cross-entropy towards "this pixel's relative error is below 5 %"; the camera loss compares
the relative poses of all ordered pairs of views (rotation entries and scale-aligned translations).

All inputs are batched (B, S, ...); ``valid`` (B, S, H, W) marks pixels with ground truth.
"""

from __future__ import annotations

from typing import cast

import torch
import torch.nn.functional as F
from torch import Tensor

from ..geometry import extri_intri_to_pose_encoding, quat_to_mat, to_homogeneous

__all__ = ["normalise_scene", "conf_regression", "vggt_loss", "pi3_loss"]


def _masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    """Mean over each sample's masked entries, then over the batch: a batch split across processes
    averages to the same loss as the whole batch on one."""
    return ((x * mask).flatten(1).sum(1) / mask.flatten(1).sum(1).clamp_min(1)).mean()


def normalise_scene(batch: dict[str, Tensor]) -> dict[str, Tensor]:
    """Ground truth in the first camera's frame, scaled to a mean point distance of 1 per sample.

    Returns ``extrinsics`` (B, S, 3, 4) world-to-camera with the first one the identity, ``points``
    (B, S, H, W, 3) in the first camera's frame, ``local_points`` (B, S, H, W, 3) in each camera's
    frame, ``depth`` (B, S, H, W) and the per-sample ``scale`` (B,) that was divided out.
    """
    ext, world, valid = batch["extrinsics"].float(), batch["world_points"].float(), batch["valid"]
    r0, t0 = ext[:, 0, :, :3], ext[:, 0, :, 3]  # (B, 3, 3), (B, 3)
    points = torch.einsum("bij,bshwj->bshwi", r0, world) + t0[:, None, None, None]  # (B, S, H, W, 3)
    rot = ext[..., :3] @ r0[:, None].transpose(-1, -2)  # R_i R_0^T: (B, S, 3, 3)
    trans = ext[..., 3] - (rot @ t0[:, None, :, None]).squeeze(-1)  # t_i - R'_i t_0: (B, S, 3)
    m = valid.float()
    scale = (points.norm(dim=-1) * m).flatten(1).sum(1) / m.flatten(1).sum(1).clamp_min(1)  # (B,)
    scale = scale.clamp_min(1e-6)
    local = torch.einsum("bsij,bshwj->bshwi", ext[..., :3], world) + ext[:, :, None, None, :, 3]
    s4 = scale[:, None, None, None]
    return {"extrinsics": torch.cat([rot, (trans / scale[:, None, None])[..., None]], dim=-1),
            "points": points / s4[..., None], "local_points": local / s4[..., None],
            "depth": batch["depth"].float() / s4, "scale": scale}


def _gradient_error(err: Tensor, mask: Tensor, weight: Tensor) -> Tensor:
    """Mean weighted |spatial gradient| of ``err`` (B, S, H, W, C) where both pixels are valid, at 2 scales."""
    total = err.new_zeros(())
    for step in (1, 2):
        e, m, w = err[:, :, ::step, ::step], mask[:, :, ::step, ::step], weight[:, :, ::step, ::step]
        for dim in (2, 3):
            n = e.shape[dim] - 1
            de = (e.narrow(dim, 1, n) - e.narrow(dim, 0, n)).abs().sum(-1)  # (B, S, H', W')
            dm = m.narrow(dim, 1, n) * m.narrow(dim, 0, n)
            total = total + _masked_mean(w.narrow(dim, 0, n) * de, dm)
    return total / 2


def conf_regression(pred: Tensor, target: Tensor, conf: Tensor, valid: Tensor, alpha: float,
                    gradient: float) -> Tensor:
    """VGGT's confidence-weighted regression: ``c * ||pred - target|| - alpha * log c`` + gradient term.

    Args:
        pred, target: (B, S, H, W, C).
        conf: (B, S, H, W), > 0 (VGGT's heads give 1 + exp(x)).
        valid: (B, S, H, W) bool.
    """
    m = valid.float()
    err = pred - target
    reg = _masked_mean(conf * err.norm(dim=-1) - alpha * conf.log(), m)
    return reg + gradient * _gradient_error(err, m, conf)


def _camera_terms(pose_enc_list: list[Tensor], target: Tensor, gamma: float = 0.6, rotation: float = 1.0) -> Tensor:
    """L1 on translation, ``rotation`` x quaternion and 0.5 x field of view, over the refinement iterations."""
    n, total = len(pose_enc_list), target.new_zeros(())
    for i, pred in enumerate(pose_enc_list):
        e = (pred.float() - target).abs()  # (B, S, 9)
        total = total + gamma ** (n - 1 - i) * (e[..., :3].mean() + rotation * e[..., 3:7].mean()
                                                + 0.5 * e[..., 7:].mean())
    return total


def _relative(c2w: Tensor) -> Tensor:
    """Relative poses inv(P_i) P_j of all pairs: (B, S, 4, 4) -> (B, S, S, 4, 4)."""
    return torch.linalg.inv(c2w)[:, :, None] @ c2w[:, None, :]


def _pair_errors(rel_pred: Tensor, rel_gt: Tensor, t_scale: Tensor | float = 1.0) -> Tensor:
    """Relative poses (B, S, S, 4, 4) compared: mean |rotation entry error| + smooth L1 of the translations (the
    predicted ones times ``t_scale``)."""
    rotation = (rel_pred[..., :3, :3] - rel_gt[..., :3, :3]).abs().mean()
    return rotation + F.smooth_l1_loss(rel_pred[..., :3, 3] * t_scale, rel_gt[..., :3, 3], beta=0.1)


def _vggt_pairs(pose_enc: Tensor, extrinsics: Tensor) -> Tensor:
    """`_pair_errors` of the cameras that a pose encoding (B, S, 9) gives against ``extrinsics`` (B, S, 3, 4)
    (both world-to-camera, in the normalised scene: translations at the same scale, no alignment)."""
    w2c = torch.cat([quat_to_mat(pose_enc[..., 3:7]), pose_enc[..., :3, None]], dim=-1)  # (B, S, 3, 4)
    c2w_pred, c2w_gt = (torch.linalg.inv(to_homogeneous(e)) for e in (w2c, extrinsics))  # (B, S, 4, 4)
    return _pair_errors(_relative(c2w_pred), _relative(c2w_gt))


def vggt_loss(outputs: dict[str, Tensor], batch: dict[str, Tensor], weights: dict[str, float]) -> dict[str, Tensor]:
    """Loss terms of the VGGT teacher (``total`` is their weighted sum)."""
    gt = normalise_scene(batch)
    height, width = batch["images"].shape[-2:]
    target = extri_intri_to_pose_encoding(gt["extrinsics"], batch["intrinsics"].float(), (height, width))
    poses = [outputs[k] for k in sorted((k for k in outputs if k.startswith("pose_enc_list.")),
                                        key=lambda k: int(k.rsplit(".", 1)[1]))]
    valid = batch["valid"]
    depth, depth_gt = outputs["depth"].float(), gt["depth"][..., None]
    if weights["log_depth"]:
        depth, depth_gt = depth.clamp_min(1e-6).log(), depth_gt.clamp_min(1e-6).log()
    terms = {
        "camera": _camera_terms(poses, target, rotation=weights.get("camera_rotation", 1.0)),
        "depth": conf_regression(depth, depth_gt, outputs["depth_conf"].float(), valid,
                                 weights["conf_alpha"], weights["gradient"]),
        "points": conf_regression(outputs["world_points"].float(), gt["points"], outputs["world_points_conf"].float(),
                                  valid, weights["conf_alpha"], weights["gradient"]),
    }
    if weights.get("camera_pairs"):
        terms["camera_pairs"] = _vggt_pairs(poses[-1].float(), gt["extrinsics"])
    terms["total"] = cast(Tensor, sum(weights[k] * v for k, v in terms.items()))
    return terms


def _global_points_error(local: Tensor, to_first: Tensor, scale: Tensor, target: Tensor, depth: Tensor,
                         mask: Tensor) -> Tensor:
    """Mean relative error of every view's points carried into the first view's frame by the predicted poses.

    A pose loss weighted by the scene: the local points are detached (they have their own loss; trained through
    this term they bent to make up for wrong poses), so a rotation error counts by how far it moves each point.

    Args:
        local: (B, S, H, W, 3) predicted local points; to_first: (B, S, 4, 4) predicted inv(P_0) P_j;
        scale: (B,) the local points' least-squares scale; target: (B, S, H, W, 3) true points in the first
        camera's frame; depth: (B, S, H, W) true depth (the errors are relative to it); mask: (B, S, H, W).
    """
    rot, trans = to_first[..., :3, :3], to_first[..., :3, 3]  # (B, S, 3, 3), (B, S, 3)
    first = torch.einsum("bsij,bshwj->bshwi", rot, local.detach()) + trans[:, :, None, None]  # (B, S, H, W, 3)
    err = (first * scale[:, None, None, None, None] - target) / depth[..., None].clamp_min(1e-3)
    return _masked_mean(err.abs().sum(-1), mask)


def pi3_loss(outputs: dict[str, Tensor], batch: dict[str, Tensor], weights: dict[str, float]) -> dict[str, Tensor]:
    """Loss terms of the Pi3 teacher (``total`` is their weighted sum); see the module docstring."""
    gt = normalise_scene(batch)
    valid = batch["valid"]
    m = valid.float()
    pred, target = outputs["local_points"].float(), gt["local_points"]  # (B, S, H, W, 3)
    w = m / target[..., 2].clamp_min(1e-3)  # (B, S, H, W): 1 / depth on valid pixels
    with torch.no_grad():  # the least-squares scale of the prediction, per sample
        num = (w[..., None] * pred * target).flatten(1).sum(1)
        den = (w[..., None] * pred * pred).flatten(1).sum(1)
        scale = (num / den.clamp_min(1e-12)).clamp_min(1e-6)  # (B,)
    # The prediction is free in scale, but its cameras' translations are read at the points' scale: keep that
    # scale near the normalised ground truth's (log-ratio penalty), or a drifting one blows the camera loss up.
    drift = ((pred.norm(dim=-1) * m).flatten(1).sum(1).clamp_min(1e-6).log()
             - (target.norm(dim=-1) * m).flatten(1).sum(1).clamp_min(1e-6).log()).square().mean()
    aligned = pred * scale[:, None, None, None, None]
    err = (aligned - target) / target[..., 2:].clamp_min(1e-3)  # relative to the true depth
    points = _masked_mean(err.abs().sum(-1), m) + weights["gradient"] * _gradient_error(err, m, torch.ones_like(m))
    with torch.no_grad():
        good = (err.norm(dim=-1) < 0.05).float()
    conf = _masked_mean(F.binary_cross_entropy_with_logits(outputs["conf"][..., 0].float(), good, reduction="none"), m)

    c2w_gt = torch.linalg.inv(to_homogeneous(gt["extrinsics"]))  # (B, S, 4, 4)
    rel_pred, rel_gt = _relative(outputs["camera_poses"].float()), _relative(c2w_gt)
    t_scale = scale.clamp(0.1, 10.0)[:, None, None, None]
    terms = {"camera": _pair_errors(rel_pred, rel_gt, t_scale), "points": points + 0.1 * drift, "conf": conf}
    if weights.get("global_points"):
        terms["global_points"] = _global_points_error(pred, rel_pred[:, 0], scale, gt["points"], target[..., 2], m)
    terms["total"] = sum(weights[k] * v for k, v in terms.items())
    return terms

