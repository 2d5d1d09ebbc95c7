"""What the commands share: argument types and flags, and how a command finds its model and samples."""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING, Any, cast

from ..errors import InputError

if TYPE_CHECKING:
    from torch import nn

    from ..adapters import Adapter
    from ..data import SizedDataset

__all__ = ["UsageError", "floats", "ints", "positive_int", "merge_arguments", "cheap_modes", "min_tokens_arg", "adapter_for",
           "teacher_for", "samples_for_args", "with_matching_truth", "model_arguments", "scene_arguments", "run_arguments"]


class UsageError(InputError):
    """Bad arguments: exit code 2, with argparse's usage line."""


def floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def ints(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected one positive integer, got {text!r}")
    return value


def merge_arguments(parser: argparse.ArgumentParser, what: str) -> None:
    """``--merge RATIO`` and ``--merge-every K``; ``what``: what the ratio adds to the command's output."""
    parser.add_argument("--merge", type=float, metavar="RATIO",
                        help=f"{what}: token merging (FastVGGT-style, this share of the eligible tokens merged) alone "
                        "and before Prime's routing")
    parser.add_argument("--merge-every", type=positive_int, default=1, metavar="K",
                        help="with --merge: K consecutive global layers share one merge plan (LiteVGGT's cached merging; "
                        "matching costs about an eighth of dense attention per layer); default 1, every layer matches")


def cheap_modes(text: str) -> tuple[str, ...]:
    """Comma-separated cheap modes (``mean``, ``surrogate``, ``strided``), in the order given."""
    modes = tuple(text.split(","))
    if any(m not in ("mean", "surrogate", "strided") for m in modes):
        raise argparse.ArgumentTypeError(f"expected cheap modes among mean,surrogate,strided, got {text!r}")
    return modes


def min_tokens_arg(text: str) -> str:
    if text != "auto" and not (text.isdigit()):
        raise argparse.ArgumentTypeError(f"expected 'auto' or a non-negative integer, got {text!r}")
    return text


def adapter_for(args: argparse.Namespace) -> Adapter:
    """The backbone's adapter; with ``--preset``, a DA3 adapter that builds checkpoints of that preset."""
    from ..adapters import get_adapter

    try:  # main's _check_inputs has refused a surgery-only backbone
        return cast("Adapter", get_adapter(args.backbone, preset=args.preset))
    except InputError as exc:  # a --preset for another backbone
        raise UsageError(str(exc)) from None


def teacher_for(adapter: Adapter, weights: str | None, artifact: str | None) -> tuple[nn.Module, dict[str, Any]]:
    """The model to work on and its record: --weights, else the teacher an artifact was distilled from, else the
    backbone's shipped trained teacher (or its tiny random configuration)."""
    from ..teachers.source import resolve_teacher

    record = None
    if artifact is not None and weights is None:
        from ..model.export import read_artifact

        record = read_artifact(artifact).summary.get("teacher")
    return resolve_teacher(adapter, weights, record=record)


def samples_for_args(args: argparse.Namespace, adapter: Adapter, teacher: dict) -> list[dict]:
    """``args.samples`` samples of ``args.views`` views: from --data, else held-out synthetic scenes."""
    dataset: SizedDataset
    if args.data:
        from ..data.folders import ImageSequences

        dataset = ImageSequences(args.data, args.views, seed=args.seed, preprocess=adapter.preprocess)
        if len(dataset) < args.samples:
            print(f"primeify: note: {args.data} gives {len(dataset)} samples of {args.views} views; using those",
                  file=sys.stderr)
    else:
        from ..data.synthetic import SyntheticScenes

        p = adapter.patch_size
        default = teacher.get("resolution") or (4 * p, 4 * p)  # a trained teacher's own, else 4 x 4 patches
        size = (args.height or default[0], args.width or default[1])
        height, width = (max(p, round(v / p) * p) for v in size)
        dataset = SyntheticScenes(args.samples, args.views, height, width, seed=args.seed)
    return [dataset[i] for i in range(min(args.samples, len(dataset)))]


def with_matching_truth(sample: dict) -> dict:
    """Ground truth is used only where it is at the resolution the model sees (preprocessing may crop)."""
    depth = sample.get("depth")
    if depth is not None and tuple(depth.shape[-2:]) != tuple(sample["images"].shape[-2:]):
        return {"images": sample["images"]}
    return sample


def model_arguments(parser: argparse.ArgumentParser, backbones: list[str], weights_help: str, *,
                    required: bool = True) -> None:
    """--backbone, --weights and --preset (for a DA3 --weights file that does not name its preset)."""
    from ..adapters.da3 import GLOBAL_PRESETS

    parser.add_argument("--backbone", required=required, choices=backbones)
    parser.add_argument("--weights", help=weights_help)
    parser.add_argument("--preset", choices=GLOBAL_PRESETS, metavar="NAME",
                        help=f"Depth Anything 3 preset of a --weights file without config.json: {', '.join(GLOBAL_PRESETS)}")


def scene_arguments(parser: argparse.ArgumentParser, what: str, samples: int, views: int = 8) -> None:
    """--data, --samples, --views, --height, --width and --seed: the scenes a command ``what``s on."""
    parser.add_argument("--data", help=f"image folders to {what} on (default: held-out synthetic scenes)")
    parser.add_argument("--samples", type=int, default=samples)
    parser.add_argument("--views", type=int, default=views)
    parser.add_argument("--height", type=int, help="synthetic scenes only (default: the trained teacher's)")
    parser.add_argument("--width", type=int, help="synthetic scenes only (default: the trained teacher's)")
    parser.add_argument("--seed", type=int, default=4321, help="of the synthetic scenes")


def run_arguments(parser: argparse.ArgumentParser, result: str, printed: str, overrides: str) -> None:
    """--out, --resume | --overwrite, --json and key=value overrides of a long run (convert, teacher train)."""
    parser.add_argument("--out", required=True, help=f"output folder for checkpoints, log and {result}")
    resume = parser.add_mutually_exclusive_group()
    resume.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
    resume.add_argument("--overwrite", action="store_true", help="replace a run already in --out")
    parser.add_argument("--json", action="store_true", help=f"print {printed} as JSON")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help=overrides)
