"""The fidelity table: teacher, Prime and its baselines at equal cost, per view count.

Rows per view count, on the same samples:

- ``teacher``: the wrapped model under the ``exact`` policy (the original function);
- ``prime``: the ``routed`` policy, the artifact's own criterion (`PrimeConfig.criterion`) at its budget or
  thresholds;
- the other criterion at the same cost (`equal_cost_rival`, calibrated per view count on other scenes than the
  table's):
  ``saliency`` (the paper's router at thresholds) beside a probe artifact, ``measured`` (the probe,
  `primeify.layers.probe_policy.ProbePolicy`) beside a saliency one;
- ``random``: heads assigned at random (``fixed``, ``order="random"``), drawn afresh for every layer and sample,
  at Prime's cost: Prime's mode mix with the cost of its decision spent on more exact heads
  (`equal_cost_fractions`);
- ``router+mean`` beside a saliency artifact: Prime's routers and thresholds, but every surrogate head
  mean-pooled instead (binary routing): the same exact heads, no surrogate;
- ``static`` where every layer has a static plan (`primeify.model.static`): the plan instead of the criterion;
- with ``merge`` (a ratio): ``merge``, token merging (`primeify.merging`) around the original attention,
  and ``prime+merge``, merging before Prime's routing.

Columns: the routing mix and its ``cost``, the attention FLOPs of the global layers as a fraction of exact
attention's, routing overhead included (`primeify.model.cost`); against ground truth depth AbsRel (sequence-aligned),
pose AUC@30 and Chamfer distance (``cd`` = acc + comp); against the teacher the same three with the teacher's
predictions as truth, and the cosine similarity of the wrapped layers' outputs (per layer in
``layer_cosines``, their mean in ``layer_cosine``). Point clouds are scored on every ``point_stride``-th pixel
in each direction to bound the nearest-neighbour cost.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from ..layers.modes import BINARY, MODE_NAMES
from ..merging.merging import merge_tokens, unmerge_tokens
from ..model.cost import layer_cost
from ..model.surgery import prime_layers
from .calibrate import budget_for, collect_probe_errors, collect_saliencies, thresholds_for
from .compare import Pass, add_counts, heads_per_mode, run_under
from .metrics import depth_metrics, pointcloud_metrics, pose_metrics, token_fidelity

if TYPE_CHECKING:
    from ..adapters import Adapter
    from ..layers.attention import PrimeAttention

__all__ = ["ROWS", "RIVALS", "fidelity_table", "equal_cost_rival", "equal_cost_fractions", "format_fidelity_table",
           "geometry_against", "first_sample"]

ROWS = ("teacher", "prime", "saliency", "measured", "random", "router+mean", "static", "merge", "prime+merge")  # where present
RIVALS = {"probe": ("saliency", "saliency"), "saliency": ("measured", "probe")}  # criterion: (its rival's row, policy)


def geometry_against(pred: dict[str, Tensor], depth: Tensor, extrinsics: Tensor, points: Tensor, valid: Tensor,
                     stride: int) -> dict[str, float]:
    """AbsRel (sequence-aligned), AUC@30 and CD of one sample's predictions (S, ...) against a truth."""
    out = {"abs_rel": float(depth_metrics(pred["depth"].float(), depth, valid, align="sequence")["abs_rel"])}
    if extrinsics.shape[0] > 1:
        out["auc@30"] = float(pose_metrics(pred["extrinsics"].float(), extrinsics)["auc@30"])
    sub = (slice(None), slice(None, None, stride), slice(None, None, stride))
    out["cd"] = float(pointcloud_metrics(pred["points"].float()[sub], points[sub], valid[sub])["cd"])
    return out


def _mean(rows: list[dict[str, float]]) -> dict[str, float]:
    return {k: sum(r[k] for r in rows) / len(rows) for k in rows[0]} if rows else {}


def _passes(adapter: Adapter, model: nn.Module, images: Tensor, static: bool, merge: float | None,
            merge_every: int, sample: int, rival: dict[str, Any] | None) -> dict[str, Pass]:
    """Every row's forward of the ``sample``-th sample (the seed of its random heads: drawn afresh per sample)."""
    runs = {"teacher": run_under(adapter.forward, model, images, "exact"),
            "prime": run_under(adapter.forward, model, images, "routed")}
    if rival is not None:
        runs[rival["row"]] = run_under(adapter.forward, model, images, rival["policy"], **rival["options"])
    heads = heads_per_mode(runs["prime"].modes)
    total = sum(heads.values())
    mix = {m: heads[m] / total for m in MODE_NAMES}
    tokens = images.shape[1] * adapter.tokens_per_frame(*images.shape[-2:])
    fractions = equal_cost_fractions(next(iter(prime_layers(model).values())), mix, tokens)
    runs["random"] = run_under(adapter.forward, model, images, "fixed", fractions=fractions, order="random",
                                seed=sample)
    if _criterion(model) == "saliency":
        runs["router+mean"] = run_under(adapter.forward, model, images, "routed", modes=BINARY)  # own thresholds
    if static:
        runs["static"] = run_under(adapter.forward, model, images, "static")
    if merge is not None:
        merge_tokens(model, merge, adapter.name, plan_every=merge_every)
        try:  # under "exact" the merged layers call the original attention: merging alone
            runs["merge"] = run_under(adapter.forward, model, images, "exact")
            runs["prime+merge"] = run_under(adapter.forward, model, images, "routed")
        finally:
            unmerge_tokens(model)
    return runs


def equal_cost_fractions(layer: PrimeAttention, mix: dict[str, float], tokens: int) -> tuple[float, ...]:
    """Random heads' fractions (`Mode` order) at Prime's cost: Prime's ``mix``, with the cost of its decision (the
    probe rows, the router) spent on more exact heads, taken from the other modes in proportion. A random draw
    decides nothing, so at Prime's own mix it would cost less than Prime."""
    prime = layer_cost(layer, mix, tokens, "routed")
    at_mix = layer_cost(layer, mix, tokens, "none")  # the same heads, no decision
    # The cost is linear in t, the share of the non-exact heads moved to exact attention (exact alone costs 1).
    t = min(1.0, max(0.0, (prime - at_mix) / (1.0 - at_mix))) if at_mix < 1.0 else 0.0
    moved = {m: share * (1.0 - t) for m, share in mix.items() if m != "exact"}
    moved["exact"] = mix["exact"] + t * (1.0 - mix["exact"])
    return tuple(moved[m] for m in MODE_NAMES)


def _criterion(model: nn.Module) -> str:
    return next(iter(prime_layers(model).values())).config.criterion


def _mix_cost(adapter: Adapter, model: nn.Module, batches: Sequence[Tensor], policy: str, decision: str,
              **options: Any) -> float:
    """The cost of ``policy`` on ``batches`` (one length): its mix there, priced by `layer_cost`."""
    totals: dict[str, dict[str, int]] = {}
    for images in batches:
        add_counts(totals, run_under(adapter.forward, model, images, policy, **options).modes)
    H, W = batches[0].shape[-2:]
    tokens = batches[0].shape[1] * adapter.tokens_per_frame(H, W)
    return layer_cost(next(iter(prime_layers(model).values())), _shares(heads_per_mode(totals)), tokens, decision)


@torch.no_grad()
def equal_cost_rival(adapter: Adapter, model: nn.Module, batches: Sequence[Tensor],
                     candidates: Sequence[float] = tuple(i / 50 for i in range(26))) -> dict[str, Any]:
    """The other criterion's routing at the cost Prime's has on ``batches`` (samples of one length, not the table's):
    of its budgets (or thresholds) sending each candidate exact share of the teacher's own heads to exact attention,
    the one whose cost there is closest. Returns the rival's ``row``, ``policy`` and ``options``, its ``cost`` and
    Prime's (``prime_cost``)."""
    row, policy = RIVALS[_criterion(model)]
    target = _mix_cost(adapter, model, batches, "routed", "routed")
    if policy == "probe":
        errors = collect_probe_errors(model, adapter.forward, batches)
        points = [{"budget": budget_for(errors, e)} for e in candidates]
        decision = "probe"
    else:
        found = collect_saliencies(model, adapter.forward, batches)
        units = next(iter(prime_layers(model).values())).config.saliency
        points = [dict(zip(("tau_low", "tau_high"), thresholds_for(found, e, 0.5, units))) for e in candidates]
        decision = "router"
    costs = [_mix_cost(adapter, model, batches, policy, decision, **point) for point in points]
    best = min(range(len(points)), key=lambda i: abs(costs[i] - target))
    return {"row": row, "policy": policy, "options": points[best], "cost": costs[best], "prime_cost": target}


@torch.no_grad()
def fidelity_table(adapter: Adapter, model: nn.Module, views: Sequence[int], samples_for: Callable[[int], list[dict]],
                   point_stride: int = 4, device: str = "cpu", merge: float | None = None,
                   merge_every: int = 1, rival: Callable[[int], dict[str, Any]] | None = None) -> dict[str, Any]:
    """The table for a wrapped model with trained routers; ``samples_for(S)`` gives the samples of S views
    (dicts with ``images``, and ground truth ``depth``, ``extrinsics``, ``world_points``, ``valid`` if known).
    ``merge`` adds the token-merging rows at that ratio, ``merge_every`` layers sharing one plan; ``rival(S)`` the other
    criterion's routing at S views (`equal_cost_rival`)."""
    layers = prime_layers(model)
    static = all(layer.static_plan is not None for layer in layers.values())
    present = {"static": static, "merge": merge is not None, "prime+merge": merge is not None,
               "router+mean": _criterion(model) == "saliency", "saliency": False, "measured": False}
    if rival is not None:
        present[RIVALS[_criterion(model)][0]] = True
    names = [n for n in ROWS if present.get(n, True)]
    table: dict[str, Any] = {}
    for count in views:
        samples = samples_for(count)
        routing = None if rival is None else rival(count)  # the rival at this length's cost
        rows: dict[str, dict[str, list]] = {name: {"gt": [], "teacher": [], "cosine": [], "per_layer": []}
                                            for name in names}
        mixes: dict[str, dict[str, int]] = {name: dict.fromkeys(MODE_NAMES, 0) for name in names}
        layer = next(iter(layers.values()))
        tokens = 0
        for index, sample in enumerate(samples):
            images = sample["images"][None].to(device)
            H, W = images.shape[-2:]
            tokens = images.shape[1] * adapter.tokens_per_frame(H, W)
            runs = _passes(adapter, model, images, static, merge, merge_every, index, routing)
            geometry = {name: first_sample(adapter.geometry(run.outputs, H, W)) for name, run in runs.items()}
            teacher_geo, teacher_layers = geometry["teacher"], runs["teacher"].layers
            t_valid = torch.isfinite(teacher_geo["depth"]) & (teacher_geo["depth"] > 0)
            for name, run in runs.items():
                geo = geometry[name]
                mixes[name] = {m: mixes[name][m] + n for m, n in heads_per_mode(run.modes).items()}
                if "depth" in sample:
                    rows[name]["gt"].append(geometry_against(geo, sample["depth"], sample["extrinsics"], sample["world_points"],
                                                    sample["valid"], point_stride))
                if name != "teacher":
                    rows[name]["teacher"].append(geometry_against(geo, teacher_geo["depth"], teacher_geo["extrinsics"],
                                                         teacher_geo["points"], t_valid, point_stride))
                    per_layer = {p: float(token_fidelity(run.layers[p], teacher_layers[p])["cosine"]) for p in layers}
                    rows[name]["per_layer"].append(per_layer)
                    rows[name]["cosine"].append(sum(per_layer.values()) / len(per_layer))
        table[str(count)] = {name: {"mix": _shares(mixes[name]),
                                    "cost": _cost(name, _shares(mixes[name]), tokens, layer),
                                    "vs_ground_truth": _mean(rows[name]["gt"]),
                                    "vs_teacher": _mean(rows[name]["teacher"]),
                                    "layer_cosine": sum(rows[name]["cosine"]) / len(rows[name]["cosine"])
                                    if rows[name]["cosine"] else 1.0,
                                    "layer_cosines": _mean(rows[name]["per_layer"])}
                             for name in names}
        table[str(count)]["samples"] = len(samples)
        if routing is not None:  # how the rival was calibrated, and to what
            table[str(count)]["rival"] = {k: routing[k] for k in ("row", "options", "cost", "prime_cost")}
    return {"views": table, "point_stride": point_stride, "rows": names,
            **({"merge": {"ratio": merge, "plan_every": merge_every}} if merge is not None else {})}


def _cost(row: str, mix: dict[str, float], tokens: int, layer: PrimeAttention) -> float:
    """The row's attention FLOPs over exact attention's (`primeify.model.cost.layer_cost`): the artifact's criterion
    decides for ``prime`` (and ``prime+merge``), the rival's for its row, the router for ``router+mean``; nothing for
    a static plan or random heads; the teacher is exact attention itself."""
    if row == "teacher":
        return 1.0
    decisions = {"prime": "routed", "prime+merge": "routed", "router+mean": "router", "saliency": "router",
                 "measured": "probe"}
    return layer_cost(layer, mix, tokens, decisions.get(row, "none"))


def first_sample(outputs: dict[str, Tensor]) -> dict[str, Tensor]:
    """The first sample of a batch of geometry, float32 on the CPU."""
    return {k: v[0].float().cpu() for k, v in outputs.items()}


def _shares(mix: dict[str, int]) -> dict[str, float]:
    total = max(1, sum(mix.values()))
    return {k: v / total for k, v in mix.items()}


def format_fidelity_table(table: dict[str, Any]) -> str:
    """One line per view count and row: mix, against ground truth, against the teacher."""
    head = (f"{'views':>5} {'row':<12} {'mean':>5} {'surr':>5} {'strid':>5} {'exact':>5} {'cost':>5} | {'AbsRel':>7} "
            f"{'AUC@30':>7} {'CD':>7} | {'AbsRel':>7} {'AUC@30':>7} {'CD':>7} {'cosine':>7}")
    lines = [f"{'':>52}| {'against ground truth':^23} | {'against the teacher':^31}", head]
    for count, rows in table["views"].items():
        for name in table.get("rows", ROWS[:4]):
            r = rows[name]
            m, gt, te = r["mix"], r["vs_ground_truth"], r["vs_teacher"]

            def cell(d: dict[str, float], key: str) -> str:
                return f"{d[key]:>7.4f}" if key in d else f"{'-':>7}"

            lines.append(f"{count:>5} {name:<12} {100 * m['mean']:>4.0f}% {100 * m['surrogate']:>4.0f}% "
                         f"{100 * m['strided']:>4.0f}% {100 * m['exact']:>4.1f}% {r['cost']:>5.3f} | {cell(gt, 'abs_rel')} "
                         f"{cell(gt, 'auc@30')} "
                         f"{cell(gt, 'cd')} | {cell(te, 'abs_rel')} {cell(te, 'auc@30')} {cell(te, 'cd')} "
                         f"{r['layer_cosine']:>7.4f}")
    if "merge" in table:
        every = table["merge"]["plan_every"]
        lines.append(f"merge: token merging at ratio {table['merge']['ratio']} (one plan per {every} "
                     f"layer{'s' if every > 1 else ''}) around the original attention; prime+merge: before Prime's routing")
    return "\n".join(lines)
