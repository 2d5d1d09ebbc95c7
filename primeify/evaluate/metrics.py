"""Reconstruction metrics of the VGGT-Prime evaluation: camera pose, depth, point cloud, token fidelity.

Poses are world-to-camera OpenCV extrinsics (convert backbone outputs with
:mod:`primeify.geometry`) scored over all frame pairs; depth is median-scale aligned; point
clouds are Umeyama aligned on pixel correspondences and scored by exact nearest neighbours.
Everything is vectorised; precision-sensitive steps run in float64.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "relative_pose_errors", "pose_auc", "pose_metrics", "median_scale", "depth_metrics", "umeyama",
    "nn_chunk_sizes", "nearest_neighbor", "voxel_downsample", "pointcloud_metrics", "token_fidelity",
]

_MIB = 2**20


# ---------------------------------------------------------------- camera pose


def _rotation_angle_deg(rot: Tensor) -> Tensor:
    """Geodesic angle of ``(..., 3, 3)`` rotations, in degrees.

    ``atan2(2 sin, 2 cos)`` from the skew part and the trace: accurate at every angle, unlike
    ``acos((tr - 1) / 2)`` which loses half the digits near 0 and 180 degrees.
    """
    skew = rot - rot.transpose(-1, -2)  # 2 sin(theta) times the axis' cross-product matrix
    skew = torch.stack([skew[..., 2, 1], skew[..., 0, 2], skew[..., 1, 0]], dim=-1)
    trace = rot.diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.rad2deg(torch.atan2(skew.norm(dim=-1), trace - 1))


def relative_pose_errors(pred_extrinsics: Tensor, gt_extrinsics: Tensor) -> tuple[Tensor, Tensor]:
    """Relative rotation and translation-direction errors over all frame pairs ``i < j``.

    The relative pose of a pair is ``E_i E_j^{-1}`` (camera ``j`` to camera ``i``): ``R_ij = R_i R_j^T``,
    ``t_ij = t_i - R_ij t_j``, as in VGGT's CO3D evaluation. Both errors are invariant to a global
    similarity transform of the predicted cameras, so no alignment is needed.

    * rotation error: the angle of ``R_ij_pred^T R_ij_gt``, in ``[0, 180]``.
    * translation error: the angle between ``t_ij_pred`` and ``t_ij_gt`` with the sign ambiguity
      removed, ``min(theta, 180 - theta)`` in ``[0, 90]``. VGGT/PoseDiffusion compute
      ``acos(|cos theta|)`` and then the same ``min``, which is identical. A zero-length translation
      (coincident camera centres) scores the worst value, 90, as VGGT's ``eps`` handling does.

    Args:
        pred_extrinsics, gt_extrinsics: ``(..., S, 3, 4)`` or ``(..., S, 4, 4)`` world-to-camera,
            OpenCV axes.

    Returns:
        ``(rot_err_deg, trans_err_deg)``, each ``(..., S*(S-1)/2)`` float64, pairs in row-major
        ``torch.triu_indices(S, S, 1)`` order ``(0,1), (0,2), ..., (S-2,S-1)``.
    """
    num_frames = pred_extrinsics.shape[-3]
    i, j = torch.triu_indices(num_frames, num_frames, 1, device=pred_extrinsics.device)

    def relative(ext: Tensor) -> tuple[Tensor, Tensor]:
        rot, trans = ext[..., :3, :3].double(), ext[..., :3, 3].double()
        rot_ij = rot[..., i, :, :] @ rot[..., j, :, :].transpose(-1, -2)  # (..., P, 3, 3)
        trans_ij = trans[..., i, :] - (rot_ij @ trans[..., j, :, None]).squeeze(-1)  # (..., P, 3)
        return rot_ij, trans_ij

    (rot_pred, trans_pred), (rot_gt, trans_gt) = relative(pred_extrinsics), relative(gt_extrinsics)
    rot_err = _rotation_angle_deg(rot_pred.transpose(-1, -2) @ rot_gt)
    # atan2(|a x b|, |a . b|) is the unsigned angle folded into [0, 90], accurate at every angle.
    cross, dot = torch.linalg.cross(trans_pred, trans_gt).norm(dim=-1), (trans_pred * trans_gt).sum(-1).abs()
    trans_err = torch.rad2deg(torch.atan2(cross, dot))
    degenerate = (trans_pred.norm(dim=-1) < 1e-12) | (trans_gt.norm(dim=-1) < 1e-12)
    return rot_err, trans_err.masked_fill(degenerate, 90.0)


def pose_auc(rot_err: Tensor, trans_err: Tensor, max_threshold: int = 30) -> Tensor:
    """AUC@max_threshold of the pose-accuracy curve, the VGGT/CO3D convention.

    ``mean over t in {1, ..., max_threshold} of fraction(max(rot_err, trans_err) < t)``, degrees.
    This equals VGGT's ``calculate_auc_np`` (mean of the cumulative 1-degree histogram), except that
    ``np.histogram`` closes its last bin, so a pair at exactly ``max_threshold`` counts there; that
    measure-zero tie is ignored here.

    Args:
        rot_err, trans_err: ``(..., P)`` rotation and translation errors in degrees.
        max_threshold: largest threshold in whole degrees.

    Returns:
        ``(...)`` AUC in ``[0, 1]``.
    """
    err = torch.maximum(rot_err, trans_err).double()
    thresholds = torch.arange(1, max_threshold + 1, device=err.device, dtype=err.dtype)
    return (err[..., None, :] < thresholds[:, None]).double().mean(-1).mean(-1)  # (..., T, P) -> (...)


def pose_metrics(pred_extrinsics: Tensor, gt_extrinsics: Tensor, thresholds: tuple[int, ...] = (30,)) -> dict[str, Tensor]:
    """RRA@t, RTA@t (fraction of pairs with rotation / translation error below ``t`` degrees) and AUC@t.

    Args:
        pred_extrinsics, gt_extrinsics: ``(..., S, 3|4, 4)`` world-to-camera, OpenCV axes.
        thresholds: degrees; each gives the keys ``rra@t``, ``rta@t`` and ``auc@t``.

    Returns:
        Dict of ``(...)`` float64 tensors in ``[0, 1]``.
    """
    rot_err, trans_err = relative_pose_errors(pred_extrinsics, gt_extrinsics)
    out = {}
    for t in thresholds:
        out[f"rra@{t}"] = (rot_err < t).double().mean(-1)
        out[f"rta@{t}"] = (trans_err < t).double().mean(-1)
        out[f"auc@{t}"] = pose_auc(rot_err, trans_err, t)
    return out


# ---------------------------------------------------------------- depth


def _masked_median(values: Tensor, valid: Tensor) -> Tensor:
    """``(..., N) -> (...)`` median of valid entries; an even count averages the two middle ones like
    ``np.median`` (``torch.median`` returns the lower). NaN where none is valid."""
    ordered = values.masked_fill(~valid, math.inf).sort(dim=-1).values  # invalid entries sort last
    count = valid.sum(-1, keepdim=True)
    lo = ordered.gather(-1, ((count - 1) // 2).clamp_min(0))
    hi = ordered.gather(-1, (count // 2).clamp_max(values.shape[-1] - 1))
    return ((lo.double() + hi.double()) / 2).squeeze(-1).masked_fill(count.squeeze(-1) == 0, math.nan)


def median_scale(pred: Tensor, gt: Tensor, valid: Tensor, align: str = "frame") -> Tensor:
    """Median scale ``median(gt) / median(pred)`` over valid pixels.

    Args:
        pred, gt, valid: ``(..., S, H, W)`` predicted and ground-truth depth, bool validity.
        align: ``"frame"`` for one scale per frame, ``"sequence"`` for one per sequence of ``S`` frames.

    Returns:
        float64 scales ``(..., S, 1, 1)`` for ``"frame"`` or ``(..., 1, 1, 1)`` for ``"sequence"``,
        broadcastable against ``pred``.
    """
    if align not in ("frame", "sequence"):
        raise ValueError(f"align must be 'frame', 'sequence' or None, got {align!r}")
    keep = 2 if align == "frame" else 3  # trailing dims folded into one median: (H, W) or (S, H, W)
    lead = pred.shape[:-keep]
    valid = valid.reshape(*lead, -1)  # (*lead, pixels)
    scale = _masked_median(gt.reshape(*lead, -1), valid) / _masked_median(pred.reshape(*lead, -1), valid)
    return scale.reshape(*lead, *([1] * keep))


def depth_metrics(
    pred: Tensor, gt: Tensor, mask: Tensor | None = None, align: str | None = "frame", delta_threshold: float = 1.25
) -> dict[str, Tensor]:
    """AbsRel and threshold accuracy of predicted depth after median scale alignment.

    Valid pixels: ``gt > 0``, ``gt`` finite and ``mask``. With ``d = scale * pred``:
    ``abs_rel = mean(|d - gt| / gt)`` and ``delta = fraction(max(d / gt, gt / d) < delta_threshold)``,
    both pooled over all valid pixels of a sequence (not averaged per frame). A non-positive ``d``
    never counts as within the threshold.

    Args:
        pred, gt: ``(..., S, H, W)`` predicted and ground-truth depth; ``gt <= 0`` means missing.
        mask: optional same-shape bool, extra validity (e.g. a depth range or a confidence cut).
        align: ``"frame"``, ``"sequence"`` (see :func:`median_scale`) or ``None`` (no scaling).
        delta_threshold: the ratio threshold, 1.25 in the literature.

    Returns:
        ``{"abs_rel", "delta", "scale"}``: ``(...)`` float64 metrics per sequence and the scales used
        (ones when ``align`` is ``None``).
    """
    valid = (gt > 0) & torch.isfinite(gt) & torch.isfinite(pred)
    if mask is not None:
        valid &= mask.bool()
    if align is None:
        scale = torch.ones((), dtype=torch.float64, device=pred.device)
    else:
        scale = median_scale(pred, gt, valid, align)
    gt64 = torch.where(valid, gt.double(), 1.0)  # placeholders keep invalid pixels finite
    ratio = torch.where(valid, scale * pred.double(), 1.0) / gt64
    per_sequence = valid.flatten(-3).sum(-1)  # (..., S, H, W) -> (...)
    abs_rel = ((ratio - 1).abs() * valid).flatten(-3).sum(-1) / per_sequence
    # max(r, 1/r) < thr  <=>  1/thr < r < thr for r > 0; the lower bound also rejects r <= 0.
    good = valid & (ratio < delta_threshold) & (ratio > 1 / delta_threshold)
    return {"abs_rel": abs_rel, "delta": good.flatten(-3).sum(-1) / per_sequence, "scale": scale}


# ---------------------------------------------------------------- point clouds


def umeyama(src: Tensor, dst: Tensor, weights: Tensor | None = None, with_scale: bool = True) -> tuple[Tensor, Tensor, Tensor]:
    """Least-squares similarity ``dst ~= s R src + t`` (Umeyama 1991), reflection-free.

    Args:
        src, dst: ``(..., N, 3)`` corresponding points.
        weights: optional ``(..., N)`` non-negative weights; a bool mask selects correspondences.
        with_scale: fit ``s``; otherwise ``s = 1`` (rigid).

    Returns:
        ``(s (...,), R (..., 3, 3), t (..., 3))`` in float64.
    """
    src, dst = src.double(), dst.double()
    w = torch.ones_like(src[..., 0]) if weights is None else weights.double()
    w = (w / w.sum(-1, keepdim=True))[..., None]  # (..., N, 1), sums to one
    mu_src, mu_dst = (w * src).sum(-2), (w * dst).sum(-2)  # (..., 3)
    src_c, dst_c = src - mu_src[..., None, :], dst - mu_dst[..., None, :]
    cov = (w * dst_c).transpose(-1, -2) @ src_c  # (..., 3, 3) = sum_n w_n dst_n src_n^T
    u, sigma, vh = torch.linalg.svd(cov)
    # Flip the weakest axis when U V^T would be a reflection.
    sign = torch.ones_like(sigma)
    sign[..., 2] = torch.sign(torch.linalg.det(u) * torch.linalg.det(vh))
    rot = u @ (sign[..., :, None] * vh)
    var_src = (w * src_c.square()).sum((-2, -1))
    scale = (sigma * sign).sum(-1) / var_src if with_scale else torch.ones_like(var_src)
    trans = mu_dst - scale[..., None] * (rot @ mu_src[..., None]).squeeze(-1)
    return scale, rot, trans


def nn_chunk_sizes(n_query: int, n_ref: int, budget_bytes: int = 256 * _MIB, itemsize: int = 8,
                   max_chunk: int = 1024) -> tuple[int, int]:
    """Query and reference chunk sizes whose distance block fits ``budget_bytes``.

    A block holds ``query_chunk * ref_chunk`` distances, counted twice for ``torch.cdist``'s
    matrix-product workspace. Chunks are capped at ``max_chunk`` because smaller chunks are tighter
    in space and let :func:`nearest_neighbor` skip more of the reference cloud.

    Args:
        n_query, n_ref: numbers of query and reference points.
        budget_bytes: memory allowed for one block; itemsize: bytes per distance (8 for float64).
        max_chunk: cap on either chunk size.

    Returns:
        ``(query_chunk, ref_chunk)``, each at least 1.
    """
    cells = max(budget_bytes // (2 * itemsize), 1)
    query_chunk = max(1, min(n_query, max_chunk, math.isqrt(cells)))
    ref_chunk = max(1, min(n_ref, max_chunk, cells // query_chunk))
    return query_chunk, ref_chunk


def _morton_order(points: Tensor, lo: Tensor, hi: Tensor, bits: int = 10) -> Tensor:
    """Permutation sorting ``(N, 3)`` points along a Z-order curve, so consecutive chunks are compact."""
    levels = 2**bits - 1
    cells = ((points - lo) / (hi - lo).clamp_min(1e-12) * levels).long().clamp(0, levels)  # (N, 3)
    code = torch.zeros_like(cells[:, 0])
    for bit in range(bits):
        for axis in range(3):
            code |= ((cells[:, axis] >> bit) & 1) << (3 * bit + axis)
    return code.argsort()


def _chunk_boxes(points: Tensor, chunk: int) -> tuple[Tensor, Tensor]:
    """Axis-aligned bounding boxes ``(C, 3)`` lows and highs of consecutive chunks of ``(N, 3)`` points."""
    chunks = points.split(chunk)
    return torch.stack([c.amin(0) for c in chunks]), torch.stack([c.amax(0) for c in chunks])


def nearest_neighbor(query: Tensor, ref: Tensor, budget_bytes: int = 256 * _MIB, dtype: torch.dtype = torch.float64,
                     max_chunk: int = 1024) -> tuple[Tensor, Tensor]:
    """Exact nearest reference point of every query point, chunked so memory stays bounded.

    Both clouds are sorted along a Z-order curve and cut into chunks of :func:`nn_chunk_sizes`. Each
    query chunk visits reference chunks nearest box first with ``torch.cdist`` and a running min,
    stops at the first box farther than every query's current best, and within a visited chunk
    only compares the queries whose point-to-box distance could still improve. Skipping by a lower
    bound keeps the search exact.

    Complexity: time ``O(N M)`` in the worst case (e.g. two far-apart clouds), about
    ``O((N + M) * chunk)`` for overlapping surfaces; memory one block within ``budget_bytes`` plus
    ``O(N + M)`` for the sorted copies and results.

    Args:
        query, ref: ``(N, 3)`` and ``(M, 3)`` points, ``M >= 1``.
        budget_bytes: memory allowed for one distance block.
        dtype: dtype of the search. ``torch.cdist``'s matrix-product form rounds distances to about
            ``sqrt(eps) * chunk extent``, so float32 (3x faster on CPU) can pick a neighbour that is
            up to ~3e-4 chunk extents too far; the distances returned are recomputed in float64.
        max_chunk: cap on chunk sizes, see :func:`nn_chunk_sizes`.

    Returns:
        ``(dist (N,) float64, index (N,) long)``: distance to and index into ``ref`` of the neighbour.
    """
    q64, r64 = query.double(), ref.double()
    lo, hi = torch.minimum(q64.amin(0), r64.amin(0)), torch.maximum(q64.amax(0), r64.amax(0))
    q_order, r_order = _morton_order(q64, lo, hi), _morton_order(r64, lo, hi)
    centre = (lo + hi) / 2  # small coordinates lose less to rounding in the search dtype
    qs, rs = (q64[q_order] - centre).to(dtype), (r64[r_order] - centre).to(dtype)
    itemsize = torch.empty((), dtype=dtype).element_size()
    q_chunk, r_chunk = nn_chunk_sizes(len(qs), len(rs), budget_bytes, itemsize, max_chunk)
    (q_lo, q_hi), (r_lo, r_hi) = _chunk_boxes(qs, q_chunk), _chunk_boxes(rs, r_chunk)
    gap = (r_lo[None] - q_hi[:, None]).clamp_min(0) + (q_lo[:, None] - r_hi[None]).clamp_min(0)  # (Cq, Cr, 3)
    box_dist, visit = gap.norm(dim=-1).sort(dim=1)  # (Cq, Cr): chunk-to-chunk lower bounds, nearest first

    best_index = torch.empty(len(qs), dtype=torch.long, device=qs.device)
    for ci, qq in enumerate(qs.split(q_chunk)):
        local = (q_lo[ci] + q_hi[ci]) / 2  # chunk-local origin keeps cdist's |a|^2 + |b|^2 - 2ab exact
        best_d = torch.full((len(qq),), math.inf, dtype=dtype, device=qs.device)
        best_i = torch.zeros(len(qq), dtype=torch.long, device=qs.device)
        for bound, cj in zip(box_dist[ci].tolist(), visit[ci].tolist()):
            if bound > best_d.max().item():
                break  # sorted bounds: no later chunk can hold a closer point
            point_bound = ((r_lo[cj] - qq).clamp_min(0) + (qq - r_hi[cj]).clamp_min(0)).norm(dim=-1)
            active = (point_bound <= best_d).nonzero().squeeze(1)
            if active.numel() == 0:
                continue
            block = torch.cdist(qq[active] - local, rs[cj * r_chunk:(cj + 1) * r_chunk] - local)
            d, i = block.min(dim=1)
            better = d < best_d[active]
            best_d[active] = torch.where(better, d, best_d[active])
            best_i[active] = torch.where(better, i + cj * r_chunk, best_i[active])
        best_index[ci * q_chunk:ci * q_chunk + len(qq)] = best_i

    index = torch.empty_like(best_index)
    index[q_order] = r_order[best_index]  # back to the callers' orders
    return (q64 - r64[index]).norm(dim=-1), index


def voxel_downsample(points: Tensor, voxel_size: float) -> Tensor:
    """Centroid of the points in each occupied cubic voxel of side ``voxel_size``.

    Args:
        points: ``(N, 3)``.
        voxel_size: voxel side, in the points' units.

    Returns:
        ``(K, 3)`` centroids, one per occupied voxel, in ``points.dtype``.
    """
    cells = torch.floor(points.double() / voxel_size).long()  # (N, 3) integer voxel coordinates
    _, inverse, counts = torch.unique(cells, dim=0, return_inverse=True, return_counts=True)
    sums = points.new_zeros(len(counts), 3, dtype=torch.float64).index_add_(0, inverse, points.double())
    return (sums / counts[:, None]).to(points.dtype)


def pointcloud_metrics(pred_points: Tensor, gt_points: Tensor, mask: Tensor | None = None, align: bool = True,
                       voxel_size: float | None = None, icp: int = 0, budget_bytes: int = 256 * _MIB) -> dict[str, Tensor]:
    """Accuracy, completeness and Chamfer distance of a predicted point map against ground truth.

    Valid pixels (``mask`` and finite in both maps) give pixel-aligned correspondences. With
    ``align``, the Umeyama similarity fitted on them maps the predicted points onto the GT frame;
    ``icp`` more iterations then refit it on nearest-neighbour correspondences (point-to-point ICP,
    as the multi-view reconstruction evaluations of Pi3 and VGGT refine it). Then, optionally after
    :func:`voxel_downsample` of both clouds:

    * ``acc`` / ``acc_median``: mean / median distance from each predicted point to its nearest GT point;
    * ``comp`` / ``comp_median``: the same from each GT point to its nearest predicted point;
    * ``cd``: ``acc + comp``, the Chamfer distance (CD) of the VGGT-Prime tables.

    Args:
        pred_points, gt_points: ``(S, H, W, 3)`` predicted and ground-truth world points.
        mask: optional ``(S, H, W)`` bool validity.
        align: fit and apply the similarity transform first.
        voxel_size: downsample both clouds to this voxel side before scoring.
        icp: ICP refinement iterations after the alignment (0: none).
        budget_bytes: memory per nearest-neighbour block, see :func:`nearest_neighbor`.

    Returns:
        Dict of float64 scalars.
    """
    valid = torch.isfinite(pred_points).all(-1) & torch.isfinite(gt_points).all(-1)
    if mask is not None:
        valid &= mask.bool()
    pred, gt = pred_points[valid].double(), gt_points[valid].double()  # (N, 3) each, corresponding rows
    if align:
        scale, rot, trans = umeyama(pred, gt)
        pred = scale * pred @ rot.T + trans
        for _ in range(icp):
            index = nearest_neighbor(pred, gt, budget_bytes)[1]
            scale, rot, trans = umeyama(pred, gt[index])
            pred = scale * pred @ rot.T + trans
    if voxel_size is not None:
        pred, gt = voxel_downsample(pred, voxel_size), voxel_downsample(gt, voxel_size)
    to_gt, to_pred = nearest_neighbor(pred, gt, budget_bytes)[0], nearest_neighbor(gt, pred, budget_bytes)[0]
    acc, comp = to_gt.mean(), to_pred.mean()
    return {"acc": acc, "comp": comp, "acc_median": to_gt.median(), "comp_median": to_pred.median(), "cd": acc + comp}


# ---------------------------------------------------------------- token fidelity


def token_fidelity(output: Tensor, reference: Tensor, rows_per_step: int = 65536) -> dict[str, Tensor]:
    """How closely a routed layer output matches the exact one.

    * ``cosine``: cosine similarity of each token's feature vector (last dim), mean over tokens.
    * ``rel_error``: ``||output - reference|| / ||reference||``, Frobenius norms over the whole tensor.

    Accumulated in float64 over ``rows_per_step`` tokens at a time, so a long sequence's layer output
    is never copied whole in float64.

    Args:
        output, reference: ``(..., C)`` the routed (approximate) and the exact layer outputs.
        rows_per_step: tokens per float64 step.

    Returns:
        ``{"cosine", "rel_error"}`` float64 scalars.
    """
    if output.shape != reference.shape:
        raise ValueError(f"output {tuple(output.shape)} and reference {tuple(reference.shape)} differ in shape")
    cos_sum = diff_sq = ref_sq = torch.zeros((), dtype=torch.float64, device=output.device)
    pairs = zip(output.reshape(-1, output.shape[-1]).split(rows_per_step),
                reference.reshape(-1, reference.shape[-1]).split(rows_per_step))  # (..., C) -> (T, C) chunks
    for out, ref in pairs:
        out, ref = out.double(), ref.double()
        cos_sum = cos_sum + F.cosine_similarity(out, ref, dim=-1).sum()
        diff_sq = diff_sq + (out - ref).square().sum()
        ref_sq = ref_sq + ref.square().sum()
    tokens = output.numel() // output.shape[-1]
    return {"cosine": cos_sum / tokens, "rel_error": diff_sq.sqrt() / ref_sq.sqrt()}
