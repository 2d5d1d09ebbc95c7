"""The ``primeify`` command line: one module per command, each a thin layer over a library function.

Exit codes: 0 success, 1 runtime failure, 2 bad usage, 130 interrupted (Ctrl-C). A bad input or a runtime failure
(a named `primeify.errors.PrimeifyError`, or an error of the OS such as a full disk) is reported in one line; any other
exception is a bug and propagates with its traceback (exit 1). ``--debug`` (before or after the command) or the
environment variable ``PRIMEIFY_DEBUG=1`` prints the traceback of a reported error too, before its line.
"""

from __future__ import annotations

import argparse
import logging
import os
import shlex
import sys
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..version import __version__
from . import analyze, bench, calibrate, convert, evaluate, inspection, recipes, teacher
from .common import UsageError

__all__ = ["main", "UsageError"]

COMMANDS = (convert, inspection, evaluate, analyze, calibrate, teacher, recipes, bench)  # in --help order


class _Parser(argparse.ArgumentParser):
    """Every command and subcommand takes --verbose and --debug (subparsers are made of the parser's own class)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        # SUPPRESS: a subcommand's default must not undo `primeify --verbose COMMAND`
        self.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                          help="show the libraries' INFO log lines too (on stderr; by default WARNING and above)")
        self.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                          help="print the traceback of an error too, not only its one-line message (or set PRIMEIFY_DEBUG=1)")


def _build_parser() -> argparse.ArgumentParser:
    from ..adapters import list_backbones

    parser = _Parser(prog="primeify", description="Routed mixture-of-heads global attention (VGGT-Prime).")
    parser.add_argument("--version", action="version", version=f"primeify {_version()}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    commands.required = True
    backbones = list_backbones()
    for command in COMMANDS:
        command.add_parser(commands, backbones)
    return parser


def _version() -> str:
    return __version__


def _configure_logging(verbose: bool) -> None:
    """Log records go to stderr, never to stdout where --json output goes: WARNING and above, INFO with --verbose.

    The libraries' records and Depth Anything 3's (its adapter routes upstream's print-based logger into `logging`).
    """
    logging.basicConfig(stream=sys.stderr, level=logging.INFO if verbose else logging.WARNING,
                        format="%(name)s: %(levelname)s: %(message)s")


def _check_inputs(args: argparse.Namespace) -> None:
    """What can be refused before any work: a backbone the CLI cannot build, a device this machine lacks, --plot
    without matplotlib."""
    if getattr(args, "backbone", None) is not None:
        from ..adapters import Adapter, get_adapter, no_builtin_model

        if not isinstance(get_adapter(args.backbone), Adapter):  # surgery only: nothing to build or run
            raise UsageError(f"--backbone {args.backbone}: {no_builtin_model(args.backbone)}")
    if getattr(args, "device", None) is not None:
        _check_device(args.device)
    if getattr(args, "plot", None):
        from ..errors import MissingPackageError
        from .plots import pyplot

        try:
            pyplot()
        except MissingPackageError as exc:
            raise UsageError(str(exc)) from None


def _check_device(name: str) -> None:
    """``--device``: a device string torch reads (else a usage error), of a device this machine has (else
    `DeviceError`, a runtime failure); torch would fail later with an AssertionError or a driver's message."""
    import torch

    from ..errors import DeviceError

    try:
        device = torch.device(name)
    except RuntimeError as exc:  # torch's message lists the device types
        raise UsageError(f"--device {name}: {exc}") from None
    if device.type == "cpu":
        return
    backend = getattr(torch, device.type, None)  # torch.cuda, torch.mps, torch.xpu, ...
    count = backend.device_count() if backend is not None and backend.is_available() else 0
    if (device.index or 0) >= count:
        raise DeviceError(f"--device {name}: torch sees {count or 'no'} {device.type} device{'' if count == 1 else 's'} "
                          "on this machine; pass --device cpu, or another index")


def _interrupted(args: argparse.Namespace, argv: Sequence[str]) -> str:
    """One line for Ctrl-C: where the run stopped and, for the long runs, the command that continues it."""
    from ..progress import open_bars

    bars = open_bars()
    for bar in bars:  # a terminal's bar ends its line; the plain lines say no more than the message below
        bar.close(summary=False)
    where = f"interrupted at {bars[-1].desc} step {bars[-1].n}/{bars[-1].total}" if bars else "interrupted"
    if args.command != "convert" and (args.command, getattr(args, "action", None)) != ("teacher", "train"):
        return where
    from ..distill.checkpoint import latest_checkpoint

    checkpoint = latest_checkpoint(Path(args.out) / "train")
    if checkpoint is None:  # nothing to lose: the same command starts the run again (see primeify.pipeline.runs)
        return f"{where}, before the first checkpoint; `{shlex.join(['primeify', *argv])}` starts the run again"
    words = ["primeify", *(word for word in argv if word not in ("--resume", "--overwrite")), "--resume"]
    return f"{where}; `{shlex.join(words)}` continues the run from {checkpoint.name}"


def _exit_code(exc: BaseException) -> int:
    """2 for bad input (usage, recipe, paths, data, weights: the errors that derive from these builtins), else 1."""
    return 2 if isinstance(exc, (ValueError, TypeError, FileNotFoundError, FileExistsError)) else 1


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = _build_parser()
    args = parser.parse_args(argv)
    _configure_logging(getattr(args, "verbose", False))
    debug = getattr(args, "debug", False) or os.environ.get("PRIMEIFY_DEBUG", "") not in ("", "0")
    from ..errors import PrimeifyError
    from .processes import finish

    try:
        _check_inputs(args)
        return finish(args.func(args))  # under a launcher every process leaves together
    except KeyboardInterrupt:
        print(f"primeify: {_interrupted(args, argv)}", file=sys.stderr)
        return 130
    except (PrimeifyError, OSError) as exc:  # anything else is a bug: its traceback shows
        if not isinstance(exc, PrimeifyError) and exc.errno is None:  # an OSError the code raised, not the OS's
            raise
        if debug:
            traceback.print_exc()
        if isinstance(exc, UsageError):
            parser.exit(2, f"primeify: error: {exc}\n")
        print(f"primeify: error: {exc}", file=sys.stderr)
        return _exit_code(exc)
