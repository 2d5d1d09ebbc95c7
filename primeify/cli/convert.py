"""`primeify convert`: a backbone in, its Prime artifact out (`primeify.pipeline.convert.convert`)."""

from __future__ import annotations

import argparse
import json
from typing import Any

from .common import model_arguments, run_arguments

__all__ = ["add_parser", "run"]


def run(args: argparse.Namespace) -> int:
    from accelerate import PartialState

    from ..pipeline.convert import convert, format_summary

    summary = convert(args.backbone, args.out, weights=args.weights, data=args.data, recipe=args.recipe,
                      overrides=args.overrides, resume=args.resume, overwrite=args.overwrite, preset=args.preset)
    if PartialState().is_main_process:  # under a launcher, the others print nothing
        print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
        print(f"artifact written to {args.out}; load it with primeify.wrap(model, artifact={str(args.out)!r})")
    return 0


def add_parser(commands: Any, backbones: list[str]) -> None:
    convert = commands.add_parser("convert", help="distil a backbone into its Prime version (an artifact)",
                                  description="Distil routers and surrogates for a backbone. With no --weights and no "
                                  "--data, runs the embedded demonstration: the backbone's shipped trained teacher "
                                  "(or, without one, its tiny random-weight configuration) on synthetic scenes.")
    model_arguments(convert, backbones, "local checkpoint file or folder of the upstream model, or a teacher folder "
                    "from `primeify teacher train` (default: the backbone's shipped trained teacher)")
    convert.add_argument("--data", help="folder of images, or of scene folders of images")
    convert.add_argument("--recipe", help="shipped recipe name or YAML path (default: the backbone's; demo without "
                         "weights and data)")
    run_arguments(convert, "the artifact", "the summary", "recipe overrides, e.g. distill.stage1.lr=3e-4")
    convert.set_defaults(func=run)
