"""`primeify analyze`: each global head's measured damage when made cheap, and how well each criterion foresees it."""

from __future__ import annotations

import argparse
import json
from typing import Any

from .common import adapter_for, cheap_modes, model_arguments, samples_for_args, scene_arguments, teacher_for

__all__ = ["add_parser", "run"]


def run(args: argparse.Namespace) -> int:
    from ..analyze.damage import format_head_damage, head_damage
    from ..model.surgery import wrap

    adapter = adapter_for(args)
    model, teacher = teacher_for(adapter, args.weights, args.artifact)
    model = wrap(model.to(args.device), args.backbone, artifact=args.artifact)  # a teacher alone: untrained routers
    samples = [s["images"].to(args.device) for s in samples_for_args(args, adapter, teacher)]
    report = head_damage(adapter, model, samples, args.modes, rows=args.rows)
    report["model"] = teacher["description"] + (f", routers of {args.artifact}" if args.artifact else ", untrained routers")
    if args.plot:
        from .plots import plot_head_damage

        plot_head_damage(report, args.plot)
    print(json.dumps(report, indent=2) if args.json else f"{report['model']}\n" + format_head_damage(report))
    return 0


def add_parser(commands: Any, backbones: list[str]) -> None:
    analyze = commands.add_parser("analyze", help="measure what each global head costs the output when made cheap, "
                                  "beside the criteria a router could use", description="Put each global head alone on "
                                  "a cheap mode (every other head exact) on calibration scenes and measure the damage "
                                  "against the model's own exact predictions; beside it the criteria (MaxAttn, entropy, the "
                                  "router's saliency, probe-row estimates) with their Spearman correlation to the damage.")
    model_arguments(analyze, backbones, "local checkpoint or teacher folder (default: the artifact's teacher, else the "
                    "shipped trained teacher)")
    analyze.add_argument("--artifact", help="artifact folder: its routers and surrogates (default: the teacher alone)")
    scene_arguments(analyze, "measure", samples=4)
    analyze.add_argument("--modes", type=cheap_modes, default=("mean", "surrogate"), help="cheap modes to measure, "
                         "comma-separated; the first one is what the Spearman correlations are taken against")
    analyze.add_argument("--rows", type=int, default=64, help="probe rows per head of the probe criteria")
    analyze.add_argument("--device", default="cpu")
    analyze.add_argument("--plot", metavar="PNG", help="write a layer x head map of the measured damage")
    analyze.add_argument("--json", action="store_true")
    analyze.set_defaults(func=run)
