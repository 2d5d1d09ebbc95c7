"""Where a teacher's depth error lies: in its patch-level layout or within the patches, and on which surfaces.

A twin predicts each p x p patch of the depth map from that patch's token. Its error has two parts:
the mean log depth of each patch (the scene's layout at the token grid, which the backbone must get
right) and the detail inside each patch (edges, slopes: the dense head's job). Swapping one part for
the truth's and scoring again says which part costs the AbsRel: ``true_patch_means`` keeps the
model's detail on the true patch means, ``true_detail`` the true detail on the model's patch means,
and ``true_patch_means_only`` is the truth's patch means with no detail at all, what a perfect
token-grid prediction scores without any head (a floor for a head that cannot place an edge inside
a patch). All in log depth after the sequence's median scale, scored as `depth_metrics` does.

`surface_errors` splits the same AbsRel by what the pixels see (the synthetic scenes' ``surface``): the
floor, the walls and the objects, each with its share of the pixels and of the error.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..data.synthetic import SURFACE_FLOOR, SURFACE_OBJECTS, SURFACE_WALLS
from ..evaluate.metrics import depth_metrics, median_scale
from .evaluate import held_out_predictions, mean_rows

if TYPE_CHECKING:
    from ..adapters import Adapter

__all__ = ["BREAKDOWN", "SURFACES", "patch_means", "depth_breakdown", "surface_errors", "evaluate_depth_breakdown"]

BREAKDOWN = ("model", "true_patch_means", "true_detail", "true_patch_means_only")
SURFACES = ("floor", "walls", "objects")


def patch_means(values: Tensor, valid: Tensor, patch: int) -> Tensor:
    """(S, H, W) -> (S, H, W): every pixel gets the mean of ``values`` over the valid pixels of its p x p patch
    (0 in a patch with none)."""
    w = valid.to(values.dtype)[:, None]  # (S, 1, H, W)
    total = F.avg_pool2d(values[:, None] * w, patch)  # (S, 1, H/p, W/p)
    count = F.avg_pool2d(w, patch)
    means = torch.where(count > 0, total / count.clamp_min(1e-12), torch.zeros_like(total))
    return F.interpolate(means, scale_factor=patch, mode="nearest")[:, 0]  # (S, H, W)


def depth_breakdown(pred: Tensor, depth: Tensor, valid: Tensor, patch: int) -> dict[str, float]:
    """Sequence-aligned AbsRel of ``pred`` (S, H, W) and of its parts swapped for the truth's (`BREAKDOWN`)."""
    pred, depth = pred.double(), depth.double()
    scaled = pred * median_scale(pred, depth, valid, align="sequence")
    lp = scaled.clamp_min(1e-12).log()
    lt = torch.where(valid, depth.clamp_min(1e-12).log(), torch.zeros_like(depth))
    mp, mt = patch_means(lp, valid, patch), patch_means(lt, valid, patch)
    parts = {"model": lp, "true_patch_means": mt + (lp - mp), "true_detail": mp + (lt - mt),
             "true_patch_means_only": mt}
    return {k: float(depth_metrics(v.exp(), depth, valid, align="sequence")["abs_rel"]) for k, v in parts.items()}


def surface_errors(pred: Tensor, depth: Tensor, valid: Tensor, surface: Tensor) -> dict[str, tuple[int, float]]:
    """Per kind of surface (`SURFACES`): its valid pixels and the sum of their relative depth errors after the
    sequence's median scale (the terms of the sequence-aligned AbsRel), from ``pred``, ``depth`` and ``surface``
    (S, H, W)."""
    pred, depth = pred.double(), depth.double()
    valid = valid & (depth > 0) & depth.isfinite()  # depth_metrics' valid pixels
    rel = (pred * median_scale(pred, depth, valid, align="sequence") - depth).abs() / depth.clamp_min(1e-12)
    surface = surface.long()
    kinds = {"floor": surface == SURFACE_FLOOR, "walls": torch.isin(surface, torch.tensor(SURFACE_WALLS)),
             "objects": surface >= SURFACE_OBJECTS}
    return {name: (int((mask & valid).sum()), float(rel[mask & valid].sum())) for name, mask in kinds.items()}


def evaluate_depth_breakdown(adapter: Adapter, model: nn.Module, data: dict[str, Any], views: int = 8,
                             scenes: int | None = None, device: str = "cpu") -> dict[str, Any]:
    """`depth_breakdown` averaged over the held-out scenes of ``data`` (a teacher config's section), as
    `evaluate_teacher` draws them, and under ``surfaces`` `surface_errors` pooled over them: per kind of surface
    its share of the pixels, its AbsRel and its share of the error."""
    scenes = scenes or data["held_out_scenes"]
    rows, sums = [], dict.fromkeys(SURFACES, (0, 0.0))
    for sample, pred in held_out_predictions(adapter, model, data, views, scenes, device):
        rows.append(depth_breakdown(pred["depth"], sample["depth"], sample["valid"], adapter.patch_size))
        for name, (n, err) in surface_errors(pred["depth"], sample["depth"], sample["valid"], sample["surface"]).items():
            sums[name] = (sums[name][0] + n, sums[name][1] + err)
    pixels, error = sum(n for n, _ in sums.values()), sum(e for _, e in sums.values())
    surfaces = {name: {"pixels": n / pixels, "abs_rel": e / max(n, 1), "error": e / error} for name, (n, e) in sums.items()}
    return {"views": views, "scenes": scenes, **mean_rows(rows), "surfaces": surfaces}
