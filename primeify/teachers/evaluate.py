"""Held-out accuracy of a teacher against ground truth and against trivial baselines.

The scenes are ``SyntheticScenes(seed=held_out_seed)``, a seed no training step draws from, so
they are scene-disjoint from training, with the default cameras whatever the training drew (a
turning aim, ``data.pan_*``, is a training choice, not a change of the benchmark). Per view count:
depth AbsRel and delta < 1.25 after median alignment per frame and per sequence, relative pose
RRA@30 / RTA@30 / AUC@30, and point accuracy, completeness and the Chamfer distance ``cd`` = acc +
comp (the paper's CD) after a similarity alignment, on every second pixel in each direction
(`POINT_STRIDE`). The baselines are measured the same way on the same scenes: a constant depth,
identity cameras, and the points that constant depth gives through the true intrinsics from
identity cameras.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from ..data.synthetic import SyntheticScenes
from ..evaluate.metrics import depth_metrics, pointcloud_metrics, pose_metrics

if TYPE_CHECKING:
    from ..adapters import Adapter

__all__ = ["METRICS", "geometry_scores", "held_out_predictions", "mean_rows", "evaluate_teacher", "format_teacher_table"]

METRICS = ("abs_rel_seq", "delta_seq", "abs_rel_frame", "delta_frame", "rra@30", "rta@30", "auc@30",
           "acc", "comp", "cd")


POINT_STRIDE = 2  # point clouds on every 2nd pixel each way: a quarter of the points, the same surfaces


def geometry_scores(pred: dict[str, Tensor], sample: dict[str, Tensor]) -> dict[str, float]:
    """Every metric of `METRICS` for one sample; ``pred`` holds ``depth`` (S, H, W), ``extrinsics``
    (S, 3|4, 4) world-to-camera and ``points`` (S, H, W, 3)."""
    valid = sample["valid"]
    out: dict[str, float] = {}
    for align, tag in (("sequence", "seq"), ("frame", "frame")):
        d = depth_metrics(pred["depth"], sample["depth"], valid, align=align)
        out[f"abs_rel_{tag}"], out[f"delta_{tag}"] = float(d["abs_rel"]), float(d["delta"])
    out.update({k: float(v) for k, v in pose_metrics(pred["extrinsics"], sample["extrinsics"]).items()})
    sub = (slice(None), slice(None, None, POINT_STRIDE), slice(None, None, POINT_STRIDE))
    c = pointcloud_metrics(pred["points"][sub], sample["world_points"][sub], valid[sub])
    out.update(acc=float(c["acc"]), comp=float(c["comp"]), cd=float(c["cd"]))
    return out


def _baseline(sample: dict[str, Tensor]) -> dict[str, Tensor]:
    """Constant depth 1 and identity cameras; points by unprojecting that depth with the true intrinsics."""
    S, H, W = sample["depth"].shape
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], dim=-1)  # (H, W, 3)
    rays = torch.einsum("sij,hwj->shwi", torch.linalg.inv(sample["intrinsics"].float()), pix)  # (S, H, W, 3), z = 1
    eye = torch.eye(3, 4).expand(S, 3, 4)
    return {"depth": torch.ones(S, H, W), "extrinsics": eye, "points": rays}


def mean_rows(rows: list[dict[str, float]]) -> dict[str, float]:
    return {k: sum(r[k] for r in rows) / len(rows) for k in rows[0]}


@torch.no_grad()
def held_out_predictions(adapter: Adapter, model: nn.Module, data: dict[str, Any], views: int, scenes: int,
                         device: str = "cpu") -> Iterator[tuple[dict[str, Tensor], dict[str, Tensor]]]:
    """(sample, prediction) for each of the first ``scenes`` held-out scenes of ``views`` views: the prediction's
    ``depth``, ``extrinsics`` and ``points`` for the first (only) sequence, float32 on the CPU."""
    height, width = data["height"], data["width"]
    dataset = SyntheticScenes(scenes, views, height, width, seed=data["held_out_seed"])
    model.eval()
    for i in range(scenes):
        sample = dataset[i]
        outputs = adapter.forward(model, sample["images"][None].to(device))
        yield sample, {k: v[0].float().cpu() for k, v in adapter.geometry(outputs, height, width).items()}


@torch.no_grad()
def evaluate_teacher(adapter: Adapter, model: nn.Module, data: dict[str, Any], views: Sequence[int] = (4, 8, 16),
                     scenes: int | None = None, device: str = "cpu") -> dict[str, Any]:
    """Teacher and baseline scores per view count on the held-out scenes of ``data`` (a teacher config's section).

    Returns ``{"seed", "scenes", "height", "width", "views": {S: {"teacher": {...}, "baseline": {...}}}}``.
    """
    scenes = scenes or data["held_out_scenes"]
    table: dict[str, Any] = {}
    for count in views:
        teacher_rows, baseline_rows = [], []
        for sample, geo in held_out_predictions(adapter, model, data, count, scenes, device):
            teacher_rows.append(geometry_scores(geo, sample))
            baseline_rows.append(geometry_scores(_baseline(sample), sample))
        table[str(count)] = {"teacher": mean_rows(teacher_rows), "baseline": mean_rows(baseline_rows)}
    return {"seed": data["held_out_seed"], "scenes": scenes, "height": data["height"], "width": data["width"],
            "views": table}


def format_teacher_table(report: dict[str, Any]) -> str:
    """The held-out table: one teacher row and one baseline row per view count."""
    head = f"{'views':>5} {'model':<9}" + "".join(f"{k:>14}" for k in METRICS)
    lines = [f"held-out synthetic scenes: seed {report['seed']}, {report['scenes']} scenes per view count, "
             f"{report['height']}x{report['width']}; depth median-aligned per sequence (seq) or per frame; "
             f"points after a similarity alignment on every {POINT_STRIDE}nd pixel (cd = acc + comp)", head]
    for count, rows in report["views"].items():
        for who in ("teacher", "baseline"):
            lines.append(f"{count:>5} {who:<9}" + "".join(f"{rows[who][k]:>14.4f}" for k in METRICS))
    return "\n".join(lines)
