"""`primeify eval`: the Prime model against its teacher (fidelity) and against ground truth.

The teacher is the same wrapped model under the ``exact`` policy (it computes the original
function), the Prime model the ``routed`` one, on the same samples. Reported, averaged over samples:

- fidelity: each wrapped layer's output (cosine, relative error), each output tensor (relative
  error), and depth / pose / point metrics of the Prime predictions with the teacher's as truth;
- ground truth, where a sample has it (synthetic scenes always do): depth AbsRel and delta<1.25
  (median-aligned), RRA/RTA/AUC@30, accuracy / completeness (means and medians) and the Chamfer distance
  CD = acc + comp after Umeyama alignment,
  for teacher and Prime side by side;
- the routing mix per layer.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from ..model.cost import layer_cost
from ..model.surgery import prime_layers
from .compare import add_counts, heads_per_mode, output_errors, run_under
from .metrics import depth_metrics, pointcloud_metrics, pose_metrics, token_fidelity

if TYPE_CHECKING:
    from ..adapters import Adapter

__all__ = ["evaluate", "format_evaluation"]


def _geometry_metrics(pred: dict[str, Tensor], truth: dict[str, Tensor], valid: Tensor | None, align: str,
                      icp: int = 0) -> dict[str, float]:
    """Depth, pose and point metrics of one sample (batch of 1) of predictions against ``truth``."""
    out: dict[str, float] = {}
    depth_valid = valid if valid is not None else truth["depth"] > 0
    d = depth_metrics(pred["depth"][0], truth["depth"][0], depth_valid[0], align=align)
    out.update(abs_rel=float(d["abs_rel"]), delta=float(d["delta"]))
    if truth["extrinsics"].shape[1] > 1:
        p = pose_metrics(pred["extrinsics"][0], truth["extrinsics"][0])
        out.update({k: float(v) for k, v in p.items()})
    c = pointcloud_metrics(pred["points"][0], truth["points"][0], depth_valid[0], icp=icp)
    out.update({k: float(v) for k, v in c.items()})
    return out


def _mean(rows: list[dict[str, float]]) -> dict[str, float]:
    keys = rows[0].keys() if rows else []
    return {k: sum(r[k] for r in rows) / len(rows) for k in keys}


@torch.no_grad()
def evaluate(adapter: Adapter, model: nn.Module, samples: Iterable[dict[str, Any]], *, align: str = "frame", icp: int = 0,
             device: str = "cpu", progress: Callable[[int], None] | None = None, policy: str = "routed") -> dict[str, Any]:
    """Evaluate a wrapped model (its routers trained) sample by sample (each ``images`` (S, 3, H, W)); Prime runs
    under ``policy``: "routed", or "static" (each layer's static plan)."""
    layer_rows: dict[str, list[dict[str, float]]] = {path: [] for path in prime_layers(model)}
    output_rows, fidelity_rows, teacher_gt, prime_gt = [], [], [], []
    mix: dict[str, dict[str, int]] = {}
    tokens = 0
    for n, sample in enumerate(samples):
        images = sample["images"].unsqueeze(0).to(device)  # (1, S, 3, H, W)
        H, W = images.shape[-2:]
        tokens = images.shape[1] * adapter.tokens_per_frame(H, W)
        teacher = run_under(adapter.forward, model, images, "exact")
        prime = run_under(adapter.forward, model, images, policy)
        add_counts(mix, prime.modes)
        for path, rows in layer_rows.items():
            rows.append({k: float(v) for k, v in token_fidelity(prime.layers[path], teacher.layers[path]).items()})
        output_rows.append(output_errors(prime.outputs, teacher.outputs))
        g_teacher, g_prime = adapter.geometry(teacher.outputs, H, W), adapter.geometry(prime.outputs, H, W)
        fidelity_rows.append(_geometry_metrics(g_prime, g_teacher, None, align, icp))
        if "depth" in sample and "extrinsics" in sample:
            truth = {"depth": sample["depth"].unsqueeze(0).to(device),
                     "extrinsics": sample["extrinsics"].unsqueeze(0).to(device),
                     "points": sample["world_points"].unsqueeze(0).to(device)}
            valid = sample["valid"].unsqueeze(0).to(device) if "valid" in sample else None
            teacher_gt.append(_geometry_metrics(g_teacher, truth, valid, align, icp))
            prime_gt.append(_geometry_metrics(g_prime, truth, valid, align, icp))
        if progress is not None:
            progress(n + 1)
    heads = heads_per_mode(mix)
    total = max(1, sum(heads.values()))
    shares = {k: v / total for k, v in heads.items()}
    layer = next(iter(prime_layers(model).values()))
    cost = layer_cost(layer, shares, tokens, "routed" if policy == "routed" else "none")
    return {
        "samples": len(output_rows),
        "routing": {"policy": policy, "mix": shares, "layers": mix, "cost": cost, "tokens": tokens},
        "layer_fidelity": {path: _mean(rows) for path, rows in layer_rows.items()},
        "output_relative_error": _mean(output_rows),
        "fidelity": _mean(fidelity_rows),
        "ground_truth": {"teacher": _mean(teacher_gt), "prime": _mean(prime_gt)} if teacher_gt else None,
    }


def format_evaluation(report: dict[str, Any]) -> str:
    lines = [f"teacher: {report['teacher']}"] if "teacher" in report else []
    lines.append(f"{report['samples']} samples")
    mix = report["routing"]["mix"]
    lines.append(f"routing mix ({report['routing'].get('policy', 'routed')}): "
                 + ", ".join(f"{k} {100 * v:.1f} %" for k, v in mix.items())
                 + f"; cost {report['routing']['cost']:.3f} of exact attention's FLOPs at {report['routing']['tokens']} "
                 "tokens, routing included")
    lines += ["", f"{'layer':<44} {'mean':>5} {'surr':>5} {'strid':>5} {'exact':>5} {'cosine':>8} {'rel err':>8}"]
    for path, counts in report["routing"]["layers"].items():
        fid = report["layer_fidelity"][path]
        lines.append(f"{path:<44} {counts['mean']:>5} {counts['surrogate']:>5} {counts['strided']:>5} {counts['exact']:>5} "
                     f"{fid['cosine']:>8.4f} {fid['rel_error']:>8.4f}")
    lines += ["", "fidelity to the teacher (Prime vs teacher predictions):"]
    lines.append("  " + ", ".join(f"{k} {v:.4f}" for k, v in report["fidelity"].items()))
    if report["ground_truth"]:
        gt = report["ground_truth"]
        lines += ["", f"{'against ground truth':<22}" + "".join(f"{k:>10}" for k in gt["teacher"])]
        for who in ("teacher", "prime"):
            lines.append(f"{who:<22}" + "".join(f"{v:>10.4f}" for v in gt[who].values()))
    return "\n".join(lines)
