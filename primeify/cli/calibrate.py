"""`primeify calibrate`: an artifact's probe budget or thresholds for a target (`primeify.evaluate.calibrate`)."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from ..errors import InputError
from .common import (
    UsageError,
    adapter_for,
    cheap_modes,
    ints,
    model_arguments,
    samples_for_args,
    scene_arguments,
    teacher_for,
)

__all__ = ["add_parser", "run"]


def _static_plan(args: argparse.Namespace, adapter: Any, model: Any, teacher: dict) -> int:
    """Derive the static plan at the artifact's thresholds over ``--static-views`` and write it into the artifact."""
    import copy

    from ..evaluate.compare import output_errors, run_under
    from ..model.export import write_static_plan
    from ..model.static import apply_plan, format_plan, plan_by_damage, plan_on

    by_views = {}
    for views in args.static_views:  # the plan must hold across lengths: samples of each
        at = copy.copy(args)
        at.views = views
        by_views[views] = [s["images"][None].to(args.device) for s in samples_for_args(at, adapter, teacher)]
    if args.by == "damage":  # the damage of each head made cheap, measured at the longest view count
        from ..analyze.damage import head_damage

        share = args.exact_share if args.exact_share is not None else _held_out_exact_share(args.artifact)
        report = head_damage(adapter, model, [x[0] for x in by_views[max(by_views)]], args.damage_modes)
        plan, summary = plan_by_damage(report, share, args.metric)
    else:
        plan, summary = plan_on(adapter.forward, model, [x for xs in by_views.values() for x in xs], args.stability)
    apply_plan(model, plan)
    errors: dict[str, dict[str, float]] = {}
    for views, xs in by_views.items():  # what freezing costs against dynamic routing, output by output
        rows: dict[str, list[dict[str, float]]] = {"routed": [], "static": []}
        for x in xs:
            teacher_out = run_under(adapter.forward, model, x, "exact").outputs
            for policy in rows:
                rows[policy].append(output_errors(run_under(adapter.forward, model, x, policy).outputs, teacher_out))
        errors[str(views)] = {f"{policy} {key}": sum(r[key] for r in got) / len(got)
                              for policy, got in rows.items() for key in got[0]}
    record = {**summary, "views": args.static_views, "samples": args.samples, "output_errors_vs_teacher": errors}
    write_static_plan(args.artifact, plan, record)
    if args.json:
        print(json.dumps(record, indent=2))
    else:
        print(format_plan(summary))
        for views, row in errors.items():
            print(f"  {views} views, relative error against the teacher: " + ", ".join(
                f"{key} {value:.4f}" for key, value in row.items() if key.split()[1] in ("depth", "pose_enc", "points")))
        print(f"static plan written to {args.artifact} (its default policy now; `primeify eval --policy routed` "
              "compares the dynamic one)")
    return 0


def _held_out_exact_share(artifact: str) -> float:
    """The share of heads the artifact routed to exact attention on its held-out samples (the paper's 8 % if not
    recorded): a plan by damage at that budget costs what routing did."""
    from ..model.export import read_artifact

    return read_artifact(artifact).mix[2]


def run(args: argparse.Namespace) -> int:
    from ..evaluate.calibrate import apply_point, choose, explore, format_tradeoff, parse_targets
    from ..model.export import write_probe_budget, write_thresholds
    from ..model.surgery import wrap

    if not args.target and not args.static:
        raise UsageError("give --target KEY=VALUE (thresholds for a target), --static (a static plan), or both")
    try:
        targets = parse_targets(args.target) if args.target else {}
    except InputError as exc:
        raise UsageError(str(exc)) from None
    adapter = adapter_for(args)
    model, teacher = teacher_for(adapter, args.weights, args.artifact)
    model = wrap(model.to(args.device), args.backbone, artifact=args.artifact)
    if not targets:
        return _static_plan(args, adapter, model, teacher)
    samples = [s["images"] for s in samples_for_args(args, adapter, teacher)]
    rows = explore(adapter, model, samples, args.mean_fraction)
    chosen, reachable = choose(rows, targets)
    wanted = ", ".join(f"{k}={v:g}" for k, v in targets.items())
    record = {"targets": targets, "reachable": reachable, "chosen": chosen, "explored": rows, "samples": len(samples),
              "data": args.data or "synthetic scenes", "mean_fraction": args.mean_fraction}
    if args.json:
        print(json.dumps(record, indent=2))
    else:
        print(f"{teacher['description']}; {len(samples)} samples; targets {wanted}")
        print(format_tradeoff(rows, chosen))
    if not reachable:
        print(f"primeify: error: no explored point meets {wanted}; the closest is exact share "
              f"{chosen['mix']['exact']:.3f}, AUC@30 vs teacher {chosen['auc_vs_teacher']:.4f}, AbsRel vs teacher "
              f"{chosen['abs_rel_vs_teacher']:.4f}; the artifact was left unchanged (loosen a target)", file=sys.stderr)
        return 1
    if "budget" in chosen:  # the probe criterion: its budget is the knob
        write_probe_budget(args.artifact, chosen["budget"], record)
        written = f"probe budget {chosen['budget']:.4g}"
    else:
        write_thresholds(args.artifact, chosen["tau_low"], chosen["tau_high"], record)
        written = f"thresholds tau_low {chosen['tau_low']:.4g}, tau_high {chosen['tau_high']:.4g}"
    if not args.json:
        print(f"{written} written to {args.artifact}")
    if args.static:  # at the routing just chosen
        apply_point(model, chosen)
        return _static_plan(args, adapter, model, teacher)
    return 0


def add_parser(commands: Any, backbones: list[str]) -> None:
    calibrate = commands.add_parser("calibrate", help="choose an artifact's probe budget (or thresholds) for a target: "
                                    "exact-head budget or fidelity floor", description="Explore exact-head shares on the "
                                    "teacher's hidden states, check each on the routed model, and write the cheapest point "
                                    "meeting every --target into the artifact: the probe's budget under the probe "
                                    "criterion, else the router's thresholds (an unreachable target leaves it unchanged, "
                                    "exit 1).")
    model_arguments(calibrate, backbones, "local checkpoint or teacher folder (default: the teacher the artifact came from)")
    calibrate.add_argument("--artifact", required=True, help="artifact folder from `primeify convert`")
    calibrate.add_argument("--target", action="append", metavar="KEY=VALUE",
                           help="exact=0.08 (exact-head share at most), auc_drop=0.01 (pose AUC@30 against the teacher "
                           "at least 1 - value), abs_rel=0.02 (depth AbsRel against the teacher at most); repeatable")
    scene_arguments(calibrate, "calibrate", samples=8)
    calibrate.add_argument("--mean-fraction", type=float, default=0.5, help="share of heads mean-pooled at each point")
    calibrate.add_argument("--device", default="cpu")
    calibrate.add_argument("--static", action="store_true",
                           help="then freeze each head to the mode the routed policy gives it (a static plan: no routing "
                           "decision at inference, the router only for surrogate heads) and write it into the artifact")
    calibrate.add_argument("--static-views", type=ints, default=[4, 8, 16],
                           help="view counts the static plan is derived on (it must hold across lengths)")
    calibrate.add_argument("--stability", type=float, default=0.9,
                           help="a head is frozen to its mode if it took it in this share of the passes, else to its "
                           "costliest frequent mode")
    calibrate.add_argument("--by", choices=("routing", "damage"), default="routing",
                           help="with --static: freeze the routed policy's modes (routing), or spend an exact-head budget "
                           "where making a head cheap does the most measured damage (damage, `primeify analyze`)")
    calibrate.add_argument("--exact-share", type=float, help="--by damage: share of all heads left exact (default: "
                           "the artifact's held-out exact share, so the plan costs what routing did)")
    calibrate.add_argument("--metric", choices=("output", "abs_rel", "auc_drop", "cd"), default="output",
                           help="--by damage: the measured damage to minimise")
    calibrate.add_argument("--damage-modes", type=cheap_modes, default=("mean", "surrogate"),
                           help="--by damage: the cheap modes measured, comma-separated")
    calibrate.add_argument("--json", action="store_true")
    calibrate.set_defaults(func=run)
