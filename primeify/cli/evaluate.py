"""`primeify eval`: Prime against its teacher and ground truth, or the trained teacher itself."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from .common import (
    UsageError,
    adapter_for,
    ints,
    merge_arguments,
    model_arguments,
    samples_for_args,
    teacher_for,
    with_matching_truth,
)

if TYPE_CHECKING:
    from ..adapters import Adapter

__all__ = ["add_parser", "run"]


def _eval_teacher(args: argparse.Namespace, adapter: Adapter) -> int:
    """`eval` without an artifact: the trained teacher itself on its held-out scenes, against trivial baselines."""
    from ..teachers.card import read_card, shipped_teacher_dir
    from ..teachers.evaluate import evaluate_teacher, format_teacher_table

    folder = args.weights or shipped_teacher_dir(args.backbone)
    if folder is None:
        raise UsageError(f"no trained {args.backbone} teacher ships with primeify: give --artifact DIR to evaluate a "
                         "conversion, or --weights DIR for a teacher trained with `primeify teacher train`")
    model, teacher = teacher_for(adapter, str(folder), None)
    data = dict(read_card(folder)["config"]["data"])
    if args.height or args.width:
        data.update(height=args.height or data["height"], width=args.width or data["width"])
    report = evaluate_teacher(adapter, model.to(args.device), data, args.views, scenes=args.samples, device=args.device)
    report.update(backbone=args.backbone, teacher=teacher["description"])
    print(json.dumps(report, indent=2) if args.json else f"{teacher['description']}\n" + format_teacher_table(report))
    return 0


def _rival(args: argparse.Namespace, adapter: Any, model: Any, teacher: dict) -> Callable[[int], dict[str, Any]]:
    """The other criterion's routing at Prime's cost at each view count, calibrated on scenes of another seed than
    the table's (so its row is scored on scenes it never saw)."""
    import copy

    from ..evaluate.table import equal_cost_rival

    def at(views: int) -> dict[str, Any]:
        other = copy.copy(args)
        other.seed, other.views = args.seed + 1, views
        batches = [s["images"][None].to(args.device) for s in samples_for_args(other, adapter, teacher)]
        return equal_cost_rival(adapter, model, batches)

    return at


def run(args: argparse.Namespace) -> int:
    from ..evaluate.runner import evaluate, format_evaluation
    from ..model.surgery import prime_layers, wrap

    adapter = adapter_for(args)
    if args.artifact is None:
        args.views = args.views or [4, 8, 16]
        return _eval_teacher(args, adapter)
    views, args.samples = args.views or [4], args.samples or 4
    model, teacher = teacher_for(adapter, args.weights, args.artifact)
    model = wrap(model.to(args.device), args.backbone, artifact=args.artifact)
    static = all(layer.static_plan is not None for layer in prime_layers(model).values())
    policy = args.policy or ("static" if static else "routed")
    if policy == "static" and not static:
        raise UsageError(f"--policy static: {args.artifact} has no static plan (write one with "
                         f"`primeify calibrate --artifact {args.artifact} --static`)")
    if len(views) > 1 or args.merge is not None:
        if args.policy is not None:
            raise UsageError("the table (several --views, or --merge) has a row per policy (routed, and static where the "
                             "artifact has a plan): drop --policy, or give one view count without --merge")
        from ..evaluate.table import fidelity_table, format_fidelity_table

        def samples_for(count: int) -> list[dict]:
            args.views = count
            return [with_matching_truth(sample) for sample in samples_for_args(args, adapter, teacher)]

        table = fidelity_table(adapter, model, views, samples_for, device=args.device, merge=args.merge,
                               merge_every=args.merge_every, rival=_rival(args, adapter, model, teacher))
        table.update(backbone=args.backbone, artifact=str(args.artifact), teacher=teacher["description"])
        print(json.dumps(table, indent=2) if args.json else f"teacher: {teacher['description']}; {args.samples} samples "
              f"per view count\n" + format_fidelity_table(table))
        return 0
    args.views = views[0]
    samples = [with_matching_truth(sample) for sample in samples_for_args(args, adapter, teacher)]
    report = evaluate(adapter, model, samples, align=args.align, icp=args.icp, device=args.device, policy=policy)
    report.update(backbone=args.backbone, artifact=str(args.artifact), data=args.data or "synthetic scenes",
                  teacher=teacher["description"])
    print(json.dumps(report, indent=2) if args.json else format_evaluation(report))
    if args.plot:
        from .plots import plot_routing

        plot_routing(report, args.plot)
    return 0


def add_parser(commands: Any, backbones: list[str]) -> None:
    evaluate = commands.add_parser("eval", help="Prime vs teacher (fidelity) and vs ground truth, side by side")
    model_arguments(evaluate, backbones, "local checkpoint or teacher folder (default: the teacher the artifact came "
                    "from; without --artifact, the shipped trained teacher)")
    evaluate.add_argument("--artifact", help="artifact folder from `primeify convert`; without it, the trained teacher "
                          "itself is measured on its held-out scenes against trivial baselines")
    evaluate.add_argument("--data", help="image folders (ground truth from cameras.json / depth/*.npy when present); "
                          "default: synthetic scenes, which always have it")
    evaluate.add_argument("--samples", type=int, help="samples (default 4; without --artifact, the teacher card's "
                          "held-out scene count per view count)")
    evaluate.add_argument("--views", type=ints, help="view count (default 4), or a comma-separated list: one table "
                          "row per view count with the random and router+mean baselines (without --artifact: the "
                          "teacher against trivial baselines, default 4,8,16)")
    evaluate.add_argument("--height", type=int, help="synthetic scenes only (default: the trained teacher's, else 4 patches)")
    evaluate.add_argument("--width", type=int, help="synthetic scenes only (default: the trained teacher's, else 4 patches)")
    evaluate.add_argument("--align", choices=["frame", "sequence"], default="frame",
                          help="median depth scale per frame or sequence")
    evaluate.add_argument("--icp", type=int, default=0, help="ICP iterations refining the point-cloud alignment")
    evaluate.add_argument("--seed", type=int, default=1234, help="of the sampled scenes (not the training ones)")
    evaluate.add_argument("--policy", choices=["routed", "static"],
                          help="how Prime runs: routed by its thresholds, or the artifact's static plan (default: the "
                          "plan where the artifact has one)")
    merge_arguments(evaluate, "add table rows (as several --views, the table)")
    evaluate.add_argument("--device", default="cpu")
    evaluate.add_argument("--json", action="store_true")
    evaluate.add_argument("--plot", help="write the routing-per-layer figure to this PNG (needs matplotlib)")
    evaluate.set_defaults(func=run)
