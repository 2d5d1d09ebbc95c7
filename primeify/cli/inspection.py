"""`primeify inspect`: the global-attention targets and what a wrap adds, without changing the model."""

from __future__ import annotations

import argparse
import json
from typing import Any

from .common import adapter_for, model_arguments

__all__ = ["add_parser", "run"]


def run(args: argparse.Namespace) -> int:
    from ..model.inspection import format_inspection, inspect
    from ..teachers.source import resolve_teacher

    model, teacher = resolve_teacher(adapter_for(args), args.weights)
    info = inspect(model, args.backbone)
    info["model"] = teacher["description"]
    print(json.dumps(info, indent=2) if args.json else f"model: {info['model']}\n" + format_inspection(info))
    return 0


def add_parser(commands: Any, backbones: list[str]) -> None:
    inspect = commands.add_parser("inspect", help="show the global-attention targets and what a wrap adds")
    model_arguments(inspect, backbones, "local checkpoint or teacher folder (default: the shipped trained teacher, "
                    "else the tiny configuration)")
    inspect.add_argument("--json", action="store_true")
    inspect.set_defaults(func=run)
