"""Routing calibrated to a target the user names: an exact-head budget, a fidelity floor, or both.

Under the probe criterion the knob is the probe's budget, else the router's thresholds. The probes' estimated
errors (or the routers' saliencies) are collected once, on the teacher's own hidden states (every layer exact,
probes or routers observing: what the distilled routers saw in training). Each candidate exact share ``e``
gives the budget that sends a share ``e`` of those errors to exact attention (or the global thresholds that
send a share ``e`` of the saliencies to exact attention and ``mean_fraction`` to mean pooling); the routed
model is then run at each candidate and checked against the teacher on the same samples: the mode mix it
really has, pose AUC@30 and depth AbsRel with the teacher's predictions as the truth, and time. The chosen
point is the cheapest (fewest exact heads) that meets every target. No candidate meeting them all is reported
as such, with the closest point, never silently capped.

Targets (``key=value``): ``exact=0.08`` (at most 8 % of heads exact on the routed model),
``auc_drop=0.01`` (pose AUC@30 against the teacher at least 0.99), ``abs_rel=0.02`` (depth AbsRel
against the teacher at most 0.02).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, Any, cast

import torch
from torch import Tensor, nn

from ..errors import InputError
from ..layers.probe_policy import ProbePolicy
from ..model.surgery import apply_probe_budget, apply_thresholds, min_tokens_set_to, prime_layers, temporary_policy
from .compare import add_counts, heads_per_mode, run_under
from .metrics import depth_metrics, pose_metrics

if TYPE_CHECKING:
    from ..adapters import Adapter

__all__ = ["TARGETS", "CANDIDATES", "parse_targets", "collect_saliencies", "collect_probe_errors", "budget_for",
           "calibrate_probe_budget", "thresholds_for", "calibrate_thresholds", "criterion_of", "apply_point", "explore",
           "choose", "format_tradeoff"]

TARGETS = ("exact", "auc_drop", "abs_rel")
CANDIDATES = (0.0, 0.02, 0.04, 0.06, 0.08, 0.10, 0.15, 0.20, 0.30, 0.50, 1.0)


def parse_targets(items: Sequence[str]) -> dict[str, float]:
    """``["exact=0.08", "auc_drop=0.01"]`` -> ``{"exact": 0.08, "auc_drop": 0.01}``, or InputError (a ValueError) saying why."""
    out: dict[str, float] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in TARGETS:
            raise InputError(f"target {item!r}: expected KEY=VALUE with KEY one of {', '.join(TARGETS)} "
                             "(e.g. exact=0.08, auc_drop=0.01, abs_rel=0.02)")
        try:
            out[key] = float(value)
        except ValueError:
            raise InputError(f"target {item!r}: {value!r} is not a number") from None
        if not 0 <= out[key] <= 1:
            raise InputError(f"target {item!r}: the value must lie in [0, 1]")
    if not out:
        raise InputError(f"give at least one target: {', '.join(t + '=...' for t in TARGETS)}")
    return out


@torch.no_grad()
def collect_saliencies(model: nn.Module, forward: Callable, batches: Iterable[Tensor]) -> Tensor:
    """Sorted saliencies of every (sample, layer, head) of ``batches``, each layer exact, routers observing."""
    layers = list(prime_layers(model).values())
    device = next(model.parameters()).device
    found = []
    # Saliencies of every sample, however short.
    with temporary_policy(model, "exact", observe=True), min_tokens_set_to(layers, 0):
        for images in batches:
            forward(model, images.to(device))
            found += [cast(Tensor, layer.last_saliency).flatten().float().cpu() for layer in layers]  # observed
    return torch.cat(found).sort().values


@torch.no_grad()
def collect_probe_errors(model: nn.Module, forward: Callable, batches: Iterable[Tensor], rows: int | None = None,
                         cheap: tuple[str, ...] | None = None) -> Tensor:
    """Sorted best estimated errors (the smallest among the probe's cheap modes) of every (sample, layer, head) of
    ``batches``, on the teacher's own hidden states: every layer exact, the probes observing (as
    `collect_saliencies` for the router).

    Args:
        rows, cheap: the probe's rows and cheap modes (None: the layers' build config, `PrimeConfig.probe_rows`
            and ``probe_modes``).
    """
    layers = list(prime_layers(model, required=True).values())
    device = next(model.parameters()).device
    options = {"observe": True, **({"rows": rows} if rows is not None else {}), **({"cheap": cheap} if cheap else {})}
    best = []
    with temporary_policy(model, "probe", **options), min_tokens_set_to(layers, 0):
        for images in batches:
            forward(model, images.to(device))
            best += [cast(ProbePolicy, layer.policy).best_error(cast(Tensor, layer.last_probe_errors)).flatten().float().cpu()
                     for layer in layers]
    return torch.cat(best).sort().values


def budget_for(errors: Tensor, exact_fraction: float) -> float:
    """The probe budget sending ``exact_fraction`` of the best estimated ``errors`` to exact attention: a head goes
    exact when even its best cheap mode's error exceeds the budget."""
    if not 0.0 <= exact_fraction <= 1.0:
        raise InputError(f"exact_fraction must be in [0, 1], got {exact_fraction}")
    return float(torch.quantile(errors, 1.0 - exact_fraction)) if exact_fraction > 0 else float(errors.max()) + 1.0


def calibrate_probe_budget(model: nn.Module, forward: Callable, batches: Iterable[Tensor], exact_fraction: float,
                           rows: int | None = None, cheap: tuple[str, ...] | None = None) -> float:
    """The `ProbePolicy` budget for one exact share, from the errors of ``batches`` (see `collect_probe_errors`)."""
    if not 0.0 <= exact_fraction <= 1.0:  # before any forward
        raise InputError(f"exact_fraction must be in [0, 1], got {exact_fraction}")
    return budget_for(collect_probe_errors(model, forward, batches, rows, cheap), exact_fraction)


def thresholds_for(s: Tensor, exact_fraction: float, mean_fraction: float, saliency: str) -> tuple[float, float]:
    """Global (tau_low, tau_high) sending ``exact_fraction`` of sorted saliencies ``s`` to exact attention and
    ``mean_fraction`` to mean pooling (fewer mean heads where few distinct saliencies leave no room)."""
    never = 1.0 if saliency == "absolute" else 1e9  # above any saliency: no exact head
    tau_high = min(never, float(torch.quantile(s, 1 - exact_fraction))) if exact_fraction > 0 else never
    tau_low = float(torch.quantile(s, mean_fraction)) if mean_fraction > 0 else 0.0
    if tau_low >= tau_high:  # keep the exact share, give up some mean heads
        tau_low = float(s[s < tau_high].max()) if bool((s < tau_high).any()) else 0.0
    return tau_low, tau_high


def calibrate_thresholds(model: nn.Module, forward: Callable, batches: Iterable[Tensor], exact_fraction: float,
                         mean_fraction: float) -> tuple[float, float]:
    """Thresholds for one exact share, from the saliencies of ``batches`` (see `collect_saliencies`)."""
    s = collect_saliencies(model, forward, batches)
    return thresholds_for(s, exact_fraction, mean_fraction, next(iter(prime_layers(model).values())).config.saliency)


def criterion_of(model: nn.Module) -> str:
    """The wrapped model's criterion (`PrimeConfig.criterion`): what its ``routed`` policy decides by."""
    return next(iter(prime_layers(model, required=True).values())).config.criterion


def apply_point(model: nn.Module, point: dict[str, Any]) -> None:
    """Give the model an explored point's routing: its probe budget, or its thresholds."""
    if "budget" in point:
        apply_probe_budget(model, point["budget"])
    else:
        apply_thresholds(model, point["tau_low"], point["tau_high"])


@torch.no_grad()
def explore(adapter: Adapter, model: nn.Module, samples: Sequence[Tensor], mean_fraction: float,
            candidates: Sequence[float] = CANDIDATES) -> list[dict[str, Any]]:
    """One row per candidate exact share: the routing that gives it (the probe's budget under the probe
    criterion, else thresholds), the routed mix, fidelity to the teacher, seconds."""
    probe = criterion_of(model) == "probe"
    batches = [images[None] for images in samples]
    found = (collect_probe_errors if probe else collect_saliencies)(model, adapter.forward, batches)
    units = next(iter(prime_layers(model).values())).config.saliency
    teacher = []
    for images in samples:
        H, W = images.shape[-2:]
        outputs = run_under(adapter.forward, model, images[None], "exact").outputs
        teacher.append({k: v.float() for k, v in adapter.geometry(outputs, H, W).items()})
    rows = []
    for fraction in candidates:
        if probe:
            point: dict[str, Any] = {"budget": budget_for(found, fraction)}
        else:
            tau = thresholds_for(found, fraction, mean_fraction, units)
            point = {"tau_low": tau[0], "tau_high": tau[1]}
        apply_point(model, point)
        totals: dict[str, dict[str, int]] = {}
        aucs, rels, began = [], [], time.perf_counter()
        for images, truth in zip(samples, teacher):
            H, W = images.shape[-2:]
            prime = run_under(adapter.forward, model, images[None], "routed")
            pred = adapter.geometry(prime.outputs, H, W)
            add_counts(totals, prime.modes)
            if images.shape[0] > 1:
                aucs.append(float(pose_metrics(pred["extrinsics"][0].float(), truth["extrinsics"][0])["auc@30"]))
            rels.append(float(depth_metrics(pred["depth"][0].float(), truth["depth"][0], align="frame")["abs_rel"]))
        counts = heads_per_mode(totals)
        total = max(1, sum(counts.values()))
        rows.append({"exact_fraction": fraction, **point, "mix": {k: v / total for k, v in counts.items()},
                     "auc_vs_teacher": sum(aucs) / len(aucs) if aucs else 1.0, "abs_rel_vs_teacher": sum(rels) / len(rels),
                     "seconds": time.perf_counter() - began})
    return rows


def _meets(row: dict[str, Any], targets: dict[str, float]) -> bool:
    return (row["mix"]["exact"] <= targets.get("exact", 1.0) + 1e-9
            and row["auc_vs_teacher"] >= 1.0 - targets.get("auc_drop", 1.0) - 1e-9
            and row["abs_rel_vs_teacher"] <= targets.get("abs_rel", float("inf")) + 1e-9)


def choose(rows: list[dict[str, Any]], targets: dict[str, float]) -> tuple[dict[str, Any], bool]:
    """The cheapest row meeting every target, and True; else the closest row (the most faithful within the exact
    budget, or the one with the fewest exact heads where no fidelity floor is set), and False."""
    meeting = [r for r in rows if _meets(r, targets)]
    if meeting:
        return min(meeting, key=lambda r: (r["mix"]["exact"], r["exact_fraction"])), True
    budget = [r for r in rows if r["mix"]["exact"] <= targets.get("exact", 1.0) + 1e-9] or rows
    if "auc_drop" in targets or "abs_rel" in targets:
        return max(budget, key=lambda r: (r["auc_vs_teacher"], -r["abs_rel_vs_teacher"])), False
    return min(rows, key=lambda r: r["mix"]["exact"]), False


def format_tradeoff(rows: list[dict[str, Any]], chosen: dict[str, Any] | None = None) -> str:
    """The explored trade-off as a table; the chosen row marked with ``*``."""
    probe = bool(rows) and "budget" in rows[0]
    routing = f"{'budget':>10}" if probe else f"{'tau_low':>10} {'tau_high':>10}"
    lines = [f"  {'asked exact':>11} {routing} {'mean':>6} {'surr':>6} {'strid':>6} {'exact':>6} "
             f"{'AUC@30 vs teacher':>18} {'AbsRel vs teacher':>18} {'seconds':>8}"]
    for r in rows:
        mark = "*" if r is chosen else " "
        m = r["mix"]
        point = f"{r['budget']:>10.4g}" if probe else f"{r['tau_low']:>10.4g} {r['tau_high']:>10.4g}"
        lines.append(f"{mark} {r['exact_fraction']:>11.2f} {point} "
                     f"{100 * m['mean']:>5.1f}% {100 * m['surrogate']:>5.1f}% {100 * m['strided']:>5.1f}% "
                     f"{100 * m['exact']:>5.1f}% {r['auc_vs_teacher']:>18.4f} {r['abs_rel_vs_teacher']:>18.4f} "
                     f"{r['seconds']:>8.2f}")
    return "\n".join(lines)
