"""Static routing plans: each head frozen to one mode, so inference needs no routing decision.

Most heads take the same mode on every input and at every length (with relative saliencies, see the
README's "Routing across lengths"). For them the router is dead weight at inference: a static plan,
read off the routed policy's own decisions on calibration samples, freezes each head. A head whose
mode is not stable takes the costliest mode it took in a real share of the passes (never a cheaper
one than the routed policy would have given it there), so a plan errs on the side of fidelity. Under
`StaticPolicy` a layer runs the router only for its surrogate heads, whose context is the router's
routing vector, and its control flow no longer depends on the data: it compiles with
``torch.compile(fullgraph=True)``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from ..errors import InputError
from ..layers.modes import COST_RANK, MODE_NAMES, Mode
from ..layers.policy import StaticPolicy  # StaticPolicy lives with the other policies
from .surgery import min_tokens_set_to, prime_layers, temporary_policy

if TYPE_CHECKING:
    from ..layers.attention import PrimeAttention

__all__ = ["StaticPolicy", "mode_statistics", "derive_plan", "plan_by_damage", "format_plan", "apply_plan", "plan_on"]


def mode_statistics(layers: dict[str, PrimeAttention], run: Callable[[Any], object], inputs: Iterable[Any]) -> dict[str, Tensor]:
    """Per layer, how often each head took each mode: (H, modes) counts over ``run(x)`` for every x of ``inputs``.

    ``layers`` are the model's Prime layers (`primeify.prime_layers`), already under the policy whose
    decisions are counted (the routed one); each sample of a batch counts once.
    """
    counts: dict[str, Tensor] = {}
    for x in inputs:
        run(x)
        for path, layer in layers.items():
            modes = layer.last_modes  # (B, H)
            if modes is None:
                continue
            one_hot = torch.nn.functional.one_hot(modes.cpu(), len(MODE_NAMES)).sum(0)  # (H, modes)
            counts[path] = counts.get(path, torch.zeros_like(one_hot)) + one_hot
    return counts


def derive_plan(counts: dict[str, Tensor], stability: float = 0.9) -> tuple[dict[str, tuple[int, ...]], dict[str, Any]]:
    """A static plan from `mode_statistics`: each head's mode where it took it in at least ``stability`` of the
    passes, else the costliest mode it took in more than ``1 - stability`` of them.

    Returns:
        The plan (layer path -> one mode per head) and a summary: heads per mode and how many were stable.
    """
    if not 0.5 < stability <= 1.0:
        raise InputError(f"stability must be in (0.5, 1], got {stability}")
    plan: dict[str, tuple[int, ...]] = {}
    stable = total = 0
    for path, c in counts.items():
        share = c.double() / c.sum(-1, keepdim=True).clamp_min(1)  # (H, modes)
        top_share, top = share.max(dim=-1)
        frequent = share > 1.0 - stability  # (H, modes) modes taken in a real share of the passes
        rank = torch.tensor([COST_RANK[Mode(m)] for m in range(len(MODE_NAMES))])  # (modes,) cost rank of each mode
        costliest = torch.where(frequent, rank, -1).argmax(-1)  # (H,) the costliest frequent mode
        modes = torch.where(top_share >= stability, top, costliest)
        plan[path] = tuple(int(m) for m in modes)
        stable += int((top_share >= stability).sum())
        total += len(modes)
    heads = {name: sum(m == i for modes in plan.values() for m in modes) for i, name in enumerate(MODE_NAMES)}
    return plan, {"stability": stability, "heads": heads, "stable_heads": stable, "total_heads": total}


def plan_by_damage(report: dict[str, Any], exact_share: float, metric: str = "output",
                   key_stride: int = 4) -> tuple[dict[str, tuple[int, ...]], dict[str, Any]]:
    """A static plan from measured head damage (`primeify.analyze.damage.head_damage`): a cost budget spent where
    it removes the most measured damage, every head in one mode (a multiple-choice knapsack over heads and modes).

    A head not made cheap costs one exact head; a strided head ``1 / key_stride`` of one (its keys); mean pooling
    and the surrogate are linear in the tokens and cost nothing against the budget. Damages are taken as adding up
    over heads (each was measured alone), and the knapsack is solved exactly by dynamic programming over the budget
    in units of a strided head.

    Args:
        report: ``head_damage``'s report; the modes it measured are the cheap modes a head may take.
        exact_share: the budget, as the share of all heads that could run exact with it (in [0, 1]).
        metric: which measured damage to minimise (`DAMAGE_METRICS`: "output", "abs_rel", "auc_drop", "cd").
        key_stride: the strided mode's stride (its heads' cost).

    Returns:
        The plan (layer path -> one mode per head) and its summary: heads per mode, the budget, the metric.
    """
    if not 0.0 <= exact_share <= 1.0:
        raise InputError(f"exact_share must be in [0, 1], got {exact_share}")
    heads = report["heads"]
    units = {"mean": 0, "surrogate": 0, "strided": 1, "exact": key_stride}  # cost in strided heads
    budget = round(exact_share * len(heads) * key_stride)
    # best[c] = (least total damage, modes) of the heads so far at a cost of at most c units
    best: list[tuple[float, tuple[str, ...]]] = [(0.0, ())] * (budget + 1)
    for h in heads:
        options = {**{m: v[metric] for m, v in h["damage"].items()}, "exact": 0.0}
        best = [min(((best[c - units[m]][0] + d, best[c - units[m]][1] + (m,)) for m, d in options.items()
                     if units[m] <= c), key=lambda option: option[0]) for c in range(budget + 1)]
    chosen = best[budget][1]
    modes: dict[str, list[int]] = {}
    for h, mode in zip(heads, chosen):
        modes.setdefault(h["layer"], []).append(MODE_NAMES.index(mode))
    plan = {path: tuple(m) for path, m in modes.items()}
    counts = {name: chosen.count(name) for name in MODE_NAMES}
    return plan, {"by": "damage", "metric": metric, "exact_share": exact_share, "key_stride": key_stride,
                  "heads": counts, "total_heads": len(heads), "damage": best[budget][0]}


def format_plan(summary: dict[str, Any]) -> str:
    """One line: heads per mode, and how the plan was made (stable heads, or measured damage)."""
    heads, total = summary["heads"], max(1, summary["total_heads"])
    mix = " / ".join(f"{heads[m]} {m}" for m in MODE_NAMES if heads[m] or m != "strided")
    line = f"static plan: {mix} heads ({100 * heads['exact'] / total:.1f} % exact)"
    if summary.get("by") == "damage":
        return f"{line}; exact where making a head cheap does the most measured damage ({summary['metric']})"
    return (f"{line}; {summary['stable_heads']} of {summary['total_heads']} heads took one mode in at least "
            f"{summary['stability']:.0%} of the passes, the others their costliest frequent mode")


def apply_plan(model: nn.Module, plan: dict[str, tuple[int, ...]]) -> nn.Module:
    """Give every Prime layer of ``model`` its static plan and run it (`set_policy(model, "static")`); every layer
    is checked before any changes."""
    layers = prime_layers(model, required=True)
    if sorted(plan) != sorted(layers):
        raise InputError(f"the plan names {sorted(plan)[:3]}..., the model's layers are {sorted(layers)[:3]}...")
    policies = {p: StaticPolicy(plan[p]) for p in layers}
    bad = [p for p, layer in layers.items() if len(policies[p].modes) != layer.num_heads]
    if bad:
        raise InputError(f"the plan's head counts do not fit the layers at {bad[:5]}")
    for p, layer in layers.items():
        layer.static_plan = layer.policy = policies[p]
    return model


def plan_on(forward: Callable[[nn.Module, Tensor], object], model: nn.Module, samples: Iterable[Tensor],
            stability: float = 0.9) -> tuple[dict[str, tuple[int, ...]], dict[str, Any]]:
    """The static plan of ``model``'s routed policy on ``samples`` (image batches, of several lengths for a plan that
    holds across lengths): `mode_statistics` under `temporary_policy(model, "routed")` with no ``min_tokens`` gate (the
    routers' decisions at every length), then `derive_plan`."""
    layers = prime_layers(model, required=True)
    # min_tokens 0: a sample shorter than the gate would run every head exact and record nothing of its routing
    with torch.inference_mode(), temporary_policy(model, "routed"), min_tokens_set_to(layers.values(), 0):
        counts = mode_statistics(layers, lambda images: forward(model, images), samples)
    return derive_plan(counts, stability)
