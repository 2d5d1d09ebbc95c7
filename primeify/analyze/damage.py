"""Head damage: what each global head costs the model's output when made cheap, and which criterion foresees it.

The paper ranks heads by the router's saliency (the largest weight of one pooled query). Whether a ranking is
any good is measured here, head by head: every other head exact, one head alone on a cheap mode (a static plan
of one layer), on calibration scenes, against the model's own exact predictions (output, depth, pose, point
errors). Beside each head, the criteria a router could decide by, from the exact pass: MaxAttn of the mean
query, the entropy of the queries' attention, the router's saliency, and the probe-row estimates of each cheap
mode's error (`primeify.layers.probe`); each criterion's Spearman correlation with the measured damage says how well it
ranks the heads. `primeify.model.static.plan_by_damage` spends a cost budget on the heads it shows matter.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from ..evaluate.compare import output_errors, run_under
from ..evaluate.table import first_sample, geometry_against
from ..layers.modes import EXACT, MODE_NAMES, PROBED
from ..layers.policy import ExactPolicy, StaticPolicy
from ..model.surgery import min_tokens_set_to, prime_layers, temporary_policy
from .attention import head_statistics

if TYPE_CHECKING:
    from ..adapters import Adapter
    from ..layers.attention import PrimeAttention

__all__ = ["head_damage", "spearman", "format_head_damage", "DAMAGE_METRICS", "CRITERIA"]

DAMAGE_METRICS = ("output", "abs_rel", "auc_drop", "cd")  # against the model's own exact predictions
# name -> sign: +1 where a larger value should mean a more important head
CRITERIA = {"max_attn": 1.0, "entropy": -1.0, "router_saliency": 1.0, "probe_mean": 1.0, "probe_surrogate": 1.0,
            "probe_strided": 1.0}


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman's rank correlation (ties take their average rank); 0.0 where either side is constant."""
    rx, ry = _ranks(torch.tensor(x, dtype=torch.float64)), _ranks(torch.tensor(y, dtype=torch.float64))
    rx, ry = rx - rx.mean(), ry - ry.mean()
    norm = float(rx.norm() * ry.norm())
    return float((rx * ry).sum()) / norm if norm > 0 else 0.0


def _ranks(t: Tensor) -> Tensor:
    order = t.argsort()
    ranks = torch.empty_like(t)
    ranks[order] = torch.arange(len(t), dtype=t.dtype)
    for value in t.unique():  # ties: the mean of their ranks
        tied = t == value
        ranks[tied] = ranks[tied].mean()
    return ranks


@torch.no_grad()
def head_damage(adapter: Adapter, model: nn.Module, samples: Sequence[Tensor], modes: Sequence[str] = ("mean", "surrogate"),
                *, rows: int = 64, point_stride: int = 4) -> dict[str, Any]:
    """Measured damage of each cheap mode alone at every head, and the criteria beside it.

    Args:
        adapter: the backbone's adapter (``forward`` and ``geometry``).
        model: a wrapped model (a teacher, or one loaded from an artifact: its routers and surrogates are used).
        samples: calibration images, each (S, 3, H, W).
        modes: the cheap modes to measure (names of `MODE_NAMES` other than exact).
        rows: probe rows per head for the probe criteria (the strided estimate at the layers' ``key_stride``).
        point_stride: pixel stride of the point-cloud distance.

    Returns:
        ``{"heads": [{"layer", "head", "damage": {mode: {metric: value}}, "criteria": {name: value}}],
        "spearman": {criterion: {metric: rho}}, "samples": n, "views": S}``; damages and criteria are means over
        the samples, the Spearman of a criterion is taken with its sign in `CRITERIA` against the damage of the
        cheapest measured mode.
    """
    layers = prime_layers(model, required=True)
    unknown = [m for m in modes if m not in MODE_NAMES or m == "exact"]
    if unknown:
        raise ValueError(f"cheap modes are {[m for m in MODE_NAMES if m != 'exact']}, got {unknown}")
    damage: dict[tuple[str, int, str], list[dict[str, float]]] = {}
    criteria: dict[tuple[str, int], dict[str, float]] = {}
    with min_tokens_set_to(layers.values(), 0):  # measured at the samples' length, whatever the gate says
        for images in samples:
            batch = images[None]
            teacher = run_under(adapter.forward, model, batch, "exact")
            _add_criteria(criteria, _criteria(adapter, model, layers, batch, rows), len(samples))
            truth = first_sample(adapter.geometry(teacher.outputs, *batch.shape[-2:]))
            valid = torch.isfinite(truth["depth"]) & (truth["depth"] > 0)
            for path, layer in layers.items():
                for head in range(layer.num_heads):
                    for mode in modes:
                        plan = [int(EXACT)] * layer.num_heads
                        plan[head] = MODE_NAMES.index(mode)
                        outputs = _one_layer_static(adapter, model, layer, batch, StaticPolicy(tuple(plan)))
                        geo = first_sample(adapter.geometry(outputs, *batch.shape[-2:]))
                        scores = geometry_against(geo, truth["depth"], truth["extrinsics"], truth["points"], valid,
                                                  point_stride)
                        errors = output_errors(outputs, teacher.outputs)
                        damage.setdefault((path, head, mode), []).append({
                            "output": sum(errors.values()) / len(errors), "abs_rel": scores["abs_rel"],
                            "auc_drop": 1.0 - scores.get("auc@30", 1.0), "cd": scores["cd"]})
    heads: list[dict[str, Any]] = [{"layer": path, "head": head,
              "damage": {mode: {k: sum(r[k] for r in damage[(path, head, mode)]) / len(samples) for k in DAMAGE_METRICS}
                         for mode in modes},
              "criteria": criteria[(path, head)]}
             for path, layer in layers.items() for head in range(layer.num_heads)]
    cheapest = modes[0]
    correlations = {name: {metric: spearman([sign * h["criteria"][name] for h in heads],
                                            [h["damage"][cheapest][metric] for h in heads]) for metric in DAMAGE_METRICS}
                    for name, sign in CRITERIA.items()}
    return {"heads": heads, "spearman": correlations, "measured_mode": cheapest, "samples": len(samples),
            "views": int(samples[0].shape[0]) if samples else 0, "rows": rows}


def _one_layer_static(adapter: Adapter, model: nn.Module, layer: PrimeAttention, batch: Tensor,
                      plan: StaticPolicy) -> dict[str, Tensor]:
    """The model's outputs with every layer exact but ``layer``, which runs ``plan``."""
    with temporary_policy(model, "exact"):
        layer.policy = plan
        try:
            return adapter.forward(model, batch)
        finally:
            layer.policy = ExactPolicy()


def _criteria(adapter: Adapter, model: nn.Module, layers: dict[str, Any], batch: Tensor,
              rows: int) -> dict[tuple[str, int], dict[str, float]]:
    """Each head's criteria on one sample, read off its q, k, v in the exact pass."""
    out: dict[tuple[str, int], dict[str, float]] = {}

    def hook(path: str, layer: Any, args: tuple, kwargs: dict) -> None:
        x, call = layer.spec.bind(args, kwargs)
        q, k, v = layer.spec.qkv(layer.routed_base, x, call)  # (B, H, N, d)
        scale = layer.spec.scale(layer.base)
        stats = head_statistics(q, k, scale)
        mean_query = (q.float().mean(dim=2, keepdim=True) @ k.float().transpose(-1, -2) * scale).softmax(-1)  # (B, H, 1, N)
        r, saliency = layer.router(q, k)  # (B, H, N), (B, H)
        probe = layer.probe_errors(q, k, v, r, rows)  # (B, H, 3) in PROBED order
        for head in range(layer.num_heads):
            out[(path, head)] = {"max_attn": float(mean_query[0, head].amax()), "entropy": float(stats["entropy"][0, head]),
                                 "router_saliency": float(saliency[0, head]),
                                 **{f"probe_{mode}": float(probe[0, head, i]) for i, mode in enumerate(PROBED)}}

    handles = [layer.register_forward_pre_hook(lambda m, a, kw, p=path: hook(p, m, a, kw), with_kwargs=True)
               for path, layer in layers.items()]
    try:
        with temporary_policy(model, "exact"):
            adapter.forward(model, batch)
    finally:
        for handle in handles:
            handle.remove()
    return out


def _add_criteria(total: dict[tuple[str, int], dict[str, float]], one: dict[tuple[str, int], dict[str, float]],
                  count: int) -> None:
    for key, values in one.items():
        row = total.setdefault(key, dict.fromkeys(values, 0.0))
        for name, value in values.items():
            row[name] += value / count


def format_head_damage(report: dict[str, Any]) -> str:
    """Per head its measured damage and criteria, then each criterion's Spearman against the damage."""
    modes = list(report["heads"][0]["damage"]) if report["heads"] else []
    names = list(CRITERIA)
    title = (f"{'layer':<32} {'head':>4} " + " ".join(f"{m + ' out':>13} {m + ' auc-':>13}" for m in modes) + " "
             + " ".join(f"{n:>15}" for n in names))
    lines = [f"head damage on {report['samples']} samples of {report['views']} views (one head cheap, every other exact; "
             "against the model's own exact predictions)", title, "-" * len(title)]
    for h in report["heads"]:
        cells = " ".join(f"{h['damage'][m]['output']:>13.4f} {h['damage'][m]['auc_drop']:>13.4f}" for m in modes)
        lines.append(f"{h['layer']:<32} {h['head']:>4} {cells} " + " ".join(f"{h['criteria'][n]:>15.4g}" for n in names))
    lines.append(f"Spearman against the damage of {report['measured_mode']} (sign: larger means more important)")
    for name, rho in report["spearman"].items():
        lines.append(f"  {name:<16} " + "  ".join(f"{metric} {value:+.2f}" for metric, value in rho.items()))
    return "\n".join(lines)
