"""`primeify recipes list|show`: the shipped recipes."""

from __future__ import annotations

import argparse
from typing import Any

__all__ = ["add_parser", "run"]


def run(args: argparse.Namespace) -> int:
    from ..pipeline.recipe import list_recipes, load_recipe

    if args.action == "list":
        print("\n".join(list_recipes()))
        return 0
    import yaml

    print(yaml.safe_dump(load_recipe(args.name), sort_keys=False), end="")
    return 0


def add_parser(commands: Any, backbones: list[str]) -> None:
    recipes = commands.add_parser("recipes", help="list or show the shipped recipes")
    recipes.add_argument("action", choices=["list", "show"])
    recipes.add_argument("name", nargs="?", default="demo")
    recipes.set_defaults(func=run)
