"""`primeify teacher train|show`: the small trained teachers (`primeify.teachers`)."""

from __future__ import annotations

import argparse
import json
from typing import Any, cast

from .common import UsageError, run_arguments

__all__ = ["add_parser", "run_train", "run_show"]


def run_train(args: argparse.Namespace) -> int:
    from ..teachers.run import format_card, train_teacher

    card = train_teacher(args.backbone, args.out, overrides=args.overrides, resume=args.resume, overwrite=args.overwrite)
    if card is not None:  # the main process
        print(json.dumps(card, indent=2) if args.json else format_card(card))
        print(f"teacher written to {args.out}; use it with --weights {args.out}")
    return 0


def run_show(args: argparse.Namespace) -> int:
    from ..teachers.card import read_card, shipped_teacher_dir
    from ..teachers.run import format_card

    folder = args.weights or shipped_teacher_dir(args.backbone)
    if folder is None:
        raise UsageError(f"no trained {args.backbone} teacher ships with primeify; train one with `primeify teacher "
                         f"train --backbone {args.backbone} --out DIR` and pass --weights DIR")
    card = read_card(folder)
    if not args.depth_breakdown:
        print(json.dumps(card, indent=2) if args.json else format_card(card))
        return 0
    from ..adapters import Adapter, get_adapter
    from ..teachers.breakdown import BREAKDOWN, evaluate_depth_breakdown
    from ..teachers.card import load_teacher

    model, card = load_teacher(folder, args.backbone)
    data = card["config"]["data"]
    adapter = cast(Adapter, get_adapter(args.backbone))  # a teacher's backbone (vggt, pi3) is built in
    report = evaluate_depth_breakdown(adapter, model, data, args.views)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"{card['name']}: depth AbsRel (sequence-aligned) on {report['scenes']} held-out scenes of {args.views} views, "
          "with parts of the prediction swapped for the truth's (primeify/teachers/breakdown.py)")
    for key in BREAKDOWN:
        print(f"  {key:<22} {report[key]:.4f}")
    print("by surface (pooled over the scenes): share of the pixels, AbsRel, share of the error")
    for key, row in report["surfaces"].items():
        print(f"  {key:<22} {row['pixels']:6.1%} {row['abs_rel']:7.4f} {row['error']:6.1%}")
    return 0


def add_parser(commands: Any, backbones: list[str]) -> None:
    teacher = commands.add_parser("teacher", help="train or show the small trained teachers (synthetic scenes)")
    teacher_kinds = teacher.add_subparsers(dest="action", metavar="ACTION")
    teacher_kinds.required = True
    from ..teachers.config import TEACHER_NAMES

    train = teacher_kinds.add_parser("train", help="train a teacher twin on synthetic scenes (reproduces a shipped one)",
                                     description="Train a small twin of the backbone on synthetic scenes with exact "
                                     "ground truth; writes model.safetensors and card.json (held-out accuracy) to --out.")
    train.add_argument("--backbone", required=True, choices=list(TEACHER_NAMES))
    run_arguments(train, "weights and card", "the card", "configuration overrides, e.g. train.steps=100")
    train.set_defaults(func=run_train)
    show = teacher_kinds.add_parser("show", help="a teacher's card: configuration, training, held-out accuracy")
    show.add_argument("--backbone", required=True, choices=list(TEACHER_NAMES))
    show.add_argument("--weights", help="teacher folder (default: the shipped one)")
    show.add_argument("--json", action="store_true")
    show.add_argument("--depth-breakdown", action="store_true",
                      help="instead of the card, run the teacher and say where its depth error lies: in the patch-level "
                      "layout or within the patches")
    show.add_argument("--views", type=int, default=8, help="views per held-out scene for --depth-breakdown")
    show.set_defaults(func=run_show)
