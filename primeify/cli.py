"""The ``primeify`` command line. Exit codes: 0 success, 1 runtime failure, 2 bad usage, 130 interrupted (Ctrl-C)."""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["main"]


class UsageError(Exception):
    """Bad arguments: exit code 2."""


def _floats(text: str, count: int | None = None) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if count is not None and len(values) != count:
        raise argparse.ArgumentTypeError(f"expected {count} comma-separated numbers, got {text!r}")
    return values


def _ints(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if any(v < 1 for v in values):
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return values


def _min_tokens(text: str) -> str:
    if text != "auto" and not (text.isdigit()):
        raise argparse.ArgumentTypeError(f"expected 'auto' or a non-negative integer, got {text!r}")
    return text


def _bench_layer(args: argparse.Namespace) -> int:
    import torch

    from .bench import bench_layer, format_layer_bench
    from .bench.layer import crossover

    if args.dim % args.heads:
        raise UsageError(f"--dim {args.dim} is not divisible by --heads {args.heads}")
    dtype = {"float32": torch.float32, "bfloat16": torch.bfloat16}[args.dtype]
    results = []
    for tokens in args.tokens:
        results.append(bench_layer(tokens, dim=args.dim, heads=args.heads, fractions=args.fractions,
                                   qk_norm=args.qk_norm, rope=args.rope, warmup=args.warmup, repeats=args.repeats,
                                   device=args.device, dtype=dtype))
        if not args.json:
            table = format_layer_bench(results[-1:])
            print(table if len(results) == 1 else table.splitlines()[-1], flush=True)
    point = crossover(results)
    if args.json:
        print(json.dumps({"device": args.device, "threads": torch.get_num_threads(), "fractions": args.fractions,
                          "crossover_tokens": point, "results": [r.to_dict() for r in results]}, indent=2))
    else:
        print(f"\n{args.device}, {torch.get_num_threads()} threads, {args.dtype}; median of {args.repeats} after "
              f"{args.warmup} warm-up; floor = q/k/v + exact heads only + proj")
        print(f"crossover: Prime is faster from {point} tokens on (set surgery.min_tokens={point})" if point else
              "crossover: Prime is not faster at any measured token count; measure longer sequences")
    return 0


def _adapter(args: argparse.Namespace) -> Any:
    """The backbone's adapter; with ``--preset``, a DA3 adapter that builds checkpoints of that preset."""
    from .adapters import get_adapter

    try:
        return get_adapter(args.backbone, preset=args.preset)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def _convert(args: argparse.Namespace) -> int:
    from .convert import convert, format_summary

    summary = convert(args.backbone, args.out, weights=args.weights, data=args.data, recipe=args.recipe,
                      overrides=args.overrides, resume=args.resume, overwrite=args.overwrite, preset=args.preset)
    if "thresholds" in summary:  # the main process
        print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
        print(f"artifact written to {args.out}; load it with primeify.wrap(model, artifact={str(args.out)!r})")
    return 0


def _inspect(args: argparse.Namespace) -> int:
    from .inspection import format_inspection, inspect

    from .teachers.source import resolve_teacher

    model, teacher = resolve_teacher(_adapter(args), args.weights)
    info = inspect(model, args.backbone)
    info["model"] = teacher["description"]
    print(json.dumps(info, indent=2) if args.json else f"model: {info['model']}\n" + format_inspection(info))
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    from . import wrap
    from .calibrate import choose, explore, format_tradeoff, parse_targets
    from .export import set_thresholds

    try:
        targets = parse_targets(args.target)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    adapter = _adapter(args)
    model, teacher = _teacher(adapter, args.weights, args.artifact)
    model = wrap(model.to(args.device), args.backbone, artifact=args.artifact)
    samples = [s["images"] for s in _samples(args, adapter, teacher)]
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
    set_thresholds(args.artifact, chosen["tau_low"], chosen["tau_high"], record)
    if not args.json:
        print(f"thresholds tau_low {chosen['tau_low']:.4g}, tau_high {chosen['tau_high']:.4g} written to {args.artifact}")
    return 0


def _samples(args: argparse.Namespace, adapter: object, teacher: dict) -> list[dict]:
    """``args.samples`` samples of ``args.views`` views: from --data, else held-out synthetic scenes."""
    if args.data:
        from .data.folders import ImageSequences

        dataset = ImageSequences(args.data, args.views, seed=args.seed, preprocess=adapter.preprocess)
        if len(dataset) < args.samples:
            print(f"primeify: note: {args.data} gives {len(dataset)} samples of {args.views} views; using those",
                  file=sys.stderr)
    else:
        from .data.synthetic import SyntheticScenes

        p = adapter.patch_size
        default = teacher.get("resolution") or (4 * p, 4 * p)  # a trained teacher's own, else 4 x 4 patches
        size = (args.height or default[0], args.width or default[1])
        dataset = SyntheticScenes(args.samples, args.views, *(max(p, round(v / p) * p) for v in size), seed=args.seed)
    return [dataset[i] for i in range(min(args.samples, len(dataset)))]


def _teacher_train(args: argparse.Namespace) -> int:
    from .teachers.run import format_card, train_teacher

    card = train_teacher(args.backbone, args.out, overrides=args.overrides, resume=args.resume, overwrite=args.overwrite)
    if card is not None:  # the main process
        print(json.dumps(card, indent=2) if args.json else format_card(card))
        print(f"teacher written to {args.out}; use it with --weights {args.out}")
    return 0


def _teacher_show(args: argparse.Namespace) -> int:
    from .teachers.card import read_card, shipped_teacher_dir
    from .teachers.run import format_card

    folder = args.weights or shipped_teacher_dir(args.backbone)
    if folder is None:
        raise UsageError(f"no trained {args.backbone} teacher ships with primeify; train one with `primeify teacher "
                         f"train --backbone {args.backbone} --out DIR` and pass --weights DIR")
    card = read_card(folder)
    print(json.dumps(card, indent=2) if args.json else format_card(card))
    return 0


def _recipes(args: argparse.Namespace) -> int:
    from .recipe import list_recipes, load_recipe

    if args.action == "list":
        print("\n".join(list_recipes()))
        return 0
    import yaml

    print(yaml.safe_dump(load_recipe(args.name), sort_keys=False), end="")
    return 0


def _teacher(adapter: object, weights: str | None, artifact: str | None) -> tuple[object, dict]:
    """The model to work on and its record: --weights, else the teacher an artifact was distilled from, else the
    backbone's shipped trained teacher (or its tiny random configuration)."""
    from .teachers.source import resolve_teacher

    record = None
    if artifact is not None and weights is None:
        from .export import read_artifact

        record = read_artifact(artifact).summary.get("teacher")
    return resolve_teacher(adapter, weights, record=record)


def _eval_teacher(args: argparse.Namespace, adapter: object) -> int:
    """`eval` without an artifact: the trained teacher itself on its held-out scenes, against trivial baselines."""
    from .teachers.card import read_card, shipped_teacher_dir
    from .teachers.evaluate import evaluate_teacher, format_teacher_table

    folder = args.weights or shipped_teacher_dir(args.backbone)
    if folder is None:
        raise UsageError(f"no trained {args.backbone} teacher ships with primeify: give --artifact DIR to evaluate a "
                         "conversion, or --weights DIR for a teacher trained with `primeify teacher train`")
    model, teacher = _teacher(adapter, str(folder), None)
    data = dict(read_card(folder)["config"]["data"])
    if args.height or args.width:
        data.update(height=args.height or data["height"], width=args.width or data["width"])
    report = evaluate_teacher(adapter, model.to(args.device), data, args.views, scenes=args.samples, device=args.device)
    report.update(backbone=args.backbone, teacher=teacher["description"])
    print(json.dumps(report, indent=2) if args.json else f"{teacher['description']}\n" + format_teacher_table(report))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from . import wrap
    from .evaluate.runner import evaluate, format_evaluation

    adapter = _adapter(args)
    if args.artifact is None:
        args.views = args.views or [4, 8, 16]
        return _eval_teacher(args, adapter)
    views, args.samples = args.views or [4], args.samples or 4
    model, teacher = _teacher(adapter, args.weights, args.artifact)
    model = wrap(model.to(args.device), args.backbone, artifact=args.artifact)
    if len(views) > 1:  # the compact table, with the baselines, per view count
        from .evaluate.table import fidelity_table, format_fidelity_table

        def samples_for(count: int) -> list[dict]:
            args.views = count
            return [_with_matching_truth(sample) for sample in _samples(args, adapter, teacher)]

        table = fidelity_table(adapter, model, views, samples_for, device=args.device)
        table.update(backbone=args.backbone, artifact=str(args.artifact), teacher=teacher["description"])
        print(json.dumps(table, indent=2) if args.json else f"teacher: {teacher['description']}; {args.samples} samples "
              f"per view count\n" + format_fidelity_table(table))
        return 0
    args.views = views[0]
    samples = [_with_matching_truth(sample) for sample in _samples(args, adapter, teacher)]
    report = evaluate(adapter, model, samples, align=args.align, icp=args.icp, device=args.device)
    report.update(backbone=args.backbone, artifact=str(args.artifact), data=args.data or "synthetic scenes",
                  teacher=teacher["description"])
    print(json.dumps(report, indent=2) if args.json else format_evaluation(report))
    if args.plot:
        from .plots import plot_routing

        plot_routing(report, args.plot)
    return 0


def _with_matching_truth(sample: dict) -> dict:
    """Ground truth is used only where it is at the resolution the model sees (preprocessing may crop)."""
    depth = sample.get("depth")
    if depth is not None and tuple(depth.shape[-2:]) != tuple(sample["images"].shape[-2:]):
        return {"images": sample["images"]}
    return sample


def _bench_model(args: argparse.Namespace) -> int:
    import torch

    from . import prime_layers, set_policy, wrap
    from .bench import bench_model, format_model_bench
    from .bench.model import calibrated_min_tokens

    if args.backbone is None:
        raise UsageError("bench needs --backbone NAME (or `bench layer` for a single layer)")
    if (args.artifact is None) == (args.fractions is None):
        raise UsageError("give exactly one of --artifact DIR (trained routers) or --fractions m,s,e (forced routing mix)")
    adapter = _adapter(args)
    model, teacher = _teacher(adapter, args.weights, args.artifact)
    model = model.to(args.device)
    for name in args.without:  # e.g. MapAnything-style VGGT: point_head,track_head skipped (world points from depth)
        children = [n for n, _ in model.named_children()]
        if name not in children:
            raise UsageError(f"--without {name}: the model has no top-level module of that name; it has {', '.join(children)}")
        setattr(model, name, None)
    if args.artifact is not None:
        wrap(model, args.backbone, artifact=args.artifact)
        mode = f"routed by the trained routers of {args.artifact}"
    else:
        wrap(model, args.backbone)
        set_policy(model, "fixed", fractions=args.fractions)
        mode = (f"routing forced to fractions mean/surrogate/exact = {'/'.join(map(str, args.fractions))} "
                "(--fractions: untrained routers, so speed is meaningful, outputs are not)")
    calibrate = args.min_tokens == "auto"
    if not calibrate:
        for layer in prime_layers(model).values():
            layer.config.min_tokens = int(args.min_tokens)
    height, width = args.height, args.width
    if height is None or width is None:  # the backbone's default, a trained teacher's own, or 4 x 4 patches
        if teacher["kind"] == "checkpoint":
            height, width = adapter.default_resolution
        else:
            height, width = teacher.get("resolution") or (4 * adapter.patch_size,) * 2
    if args.dtype == "auto":
        args.dtype = "bfloat16" if torch.device(args.device).type == "cuda" else "float32"
    dtype = {"float32": torch.float32, "bfloat16": torch.bfloat16}[args.dtype]
    if not args.json:
        print(f"{args.backbone} ({teacher['description']}), "
              f"{height}x{width}, {args.device} {args.dtype}, {torch.get_num_threads()} threads; {mode}")
        print(format_model_bench([]), flush=True)
    rows = bench_model(adapter.forward, model, args.frames, height=height, width=width,
                       tokens_per_frame=adapter.tokens_per_frame(height, width), warmup=args.warmup, repeats=args.repeats,
                       device=args.device, dtype=dtype, measure_flops=not args.no_flops, calibrate=calibrate,
                       log=None if args.json else (lambda row: print(format_model_bench([row], header=False), flush=True)))
    gate = calibrated_min_tokens(rows) if calibrate else int(args.min_tokens)
    if args.json:
        print(json.dumps({"backbone": args.backbone, "mode": mode, "height": height, "width": width, "device": args.device,
                          "dtype": args.dtype, "threads": torch.get_num_threads(), "min_tokens": gate,
                          "min_tokens_calibrated": calibrate, "rows": [r.to_dict() for r in rows]}, indent=2))
    elif calibrate:
        print(f"min_tokens calibrated: routing pays from {gate} tokens on (surgery.min_tokens={gate}); rows below "
              "run exact attention" if gate else "min_tokens calibrated: routing paid at no measured frame count; all "
              "rows ran exact attention")
    if args.plot:
        from .plots import plot_latency

        plot_latency(rows, args.plot, args.backbone)
    return 0


def _preset_argument(parser: argparse.ArgumentParser) -> None:
    """--preset, for a DA3 --weights file that does not name its preset (no config.json beside it)."""
    from .adapters.da3 import GLOBAL_PRESETS

    parser.add_argument("--preset", choices=GLOBAL_PRESETS, metavar="NAME",
                        help=f"Depth Anything 3 preset of a --weights file without config.json: {', '.join(GLOBAL_PRESETS)}")


def _run_arguments(parser: argparse.ArgumentParser, result: str, printed: str, overrides: str) -> None:
    """--out, --resume | --overwrite, --json and key=value overrides of a long run (convert, teacher train)."""
    parser.add_argument("--out", required=True, help=f"output folder for checkpoints, log and {result}")
    resume = parser.add_mutually_exclusive_group()
    resume.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
    resume.add_argument("--overwrite", action="store_true", help="replace a run already in --out")
    parser.add_argument("--json", action="store_true", help=f"print {printed} as JSON")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help=overrides)


class _Parser(argparse.ArgumentParser):
    """Every command and subcommand takes --verbose (subparsers are made of the parser's own class)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        # SUPPRESS: a subcommand's default must not undo `primeify --verbose COMMAND`
        self.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                          help="show the libraries' INFO log lines too (on stderr; by default WARNING and above)")


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="primeify", description="Routed mixture-of-heads global attention (VGGT-Prime).")
    parser.add_argument("--version", action="version", version=f"primeify {_version()}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    commands.required = True

    from .adapters import list_backbones

    backbones = list_backbones()
    convert = commands.add_parser("convert", help="distil a backbone into its Prime version (an artifact)",
                                  description="Distil routers and surrogates for a backbone. With no --weights and no "
                                  "--data, runs the embedded demonstration: a tiny backbone on synthetic scenes.")
    convert.add_argument("--backbone", required=True, choices=backbones)
    convert.add_argument("--weights", help="local checkpoint file or folder of the upstream model, or a teacher folder "
                         "from `primeify teacher train` (default: the backbone's shipped trained teacher)")
    convert.add_argument("--data", help="folder of images, or of scene folders of images")
    convert.add_argument("--recipe", help="shipped recipe name or YAML path (default: the backbone's; demo without weights and data)")
    _preset_argument(convert)
    _run_arguments(convert, "the artifact", "the summary", "recipe overrides, e.g. distill.stage1.lr=3e-4")
    convert.set_defaults(func=_convert)

    inspect = commands.add_parser("inspect", help="show the global-attention targets and what a wrap adds")
    inspect.add_argument("--backbone", required=True, choices=backbones)
    inspect.add_argument("--weights", help="local checkpoint or teacher folder (default: the shipped trained teacher, "
                         "else the tiny configuration)")
    _preset_argument(inspect)
    inspect.add_argument("--json", action="store_true")
    inspect.set_defaults(func=_inspect)

    evaluate = commands.add_parser("eval", help="Prime vs teacher (fidelity) and vs ground truth, side by side")
    evaluate.add_argument("--backbone", required=True, choices=backbones)
    evaluate.add_argument("--weights", help="local checkpoint or teacher folder (default: the teacher the artifact came "
                          "from; without --artifact, the shipped trained teacher)")
    _preset_argument(evaluate)
    evaluate.add_argument("--artifact", help="artifact folder from `primeify convert`; without it, the trained teacher "
                          "itself is measured on its held-out scenes against trivial baselines")
    evaluate.add_argument("--data", help="image folders (ground truth from cameras.json / depth/*.npy when present); "
                          "default: synthetic scenes, which always have it")
    evaluate.add_argument("--samples", type=int, help="samples (default 4; without --artifact, the teacher card's "
                          "held-out scene count per view count)")
    evaluate.add_argument("--views", type=_ints, help="view count (default 4), or a comma-separated list: one table "
                          "row per view count with the random and router+mean baselines (without --artifact: the "
                          "teacher against trivial baselines, default 4,8,16)")
    evaluate.add_argument("--height", type=int, help="synthetic scenes only (default: the trained teacher's, else 4 patches)")
    evaluate.add_argument("--width", type=int, help="synthetic scenes only (default: the trained teacher's, else 4 patches)")
    evaluate.add_argument("--align", choices=["frame", "sequence"], default="frame", help="median depth scale per frame or sequence")
    evaluate.add_argument("--icp", type=int, default=0, help="ICP iterations refining the point-cloud alignment")
    evaluate.add_argument("--seed", type=int, default=1234, help="of the sampled scenes (not the training ones)")
    evaluate.add_argument("--device", default="cpu")
    evaluate.add_argument("--json", action="store_true")
    evaluate.add_argument("--plot", help="write the routing-per-layer figure to this PNG (needs matplotlib)")
    evaluate.set_defaults(func=_eval)

    calibrate = commands.add_parser("calibrate", help="choose an artifact's thresholds for a target: exact-head budget "
                                    "or fidelity floor", description="Explore exact-head shares on the teacher's hidden "
                                    "states, check each on the routed model, and write the cheapest point meeting every "
                                    "--target into the artifact (an unreachable target leaves it unchanged, exit 1).")
    calibrate.add_argument("--backbone", required=True, choices=backbones)
    calibrate.add_argument("--artifact", required=True, help="artifact folder from `primeify convert`")
    calibrate.add_argument("--weights", help="local checkpoint or teacher folder (default: the teacher the artifact came from)")
    _preset_argument(calibrate)
    calibrate.add_argument("--target", action="append", required=True, metavar="KEY=VALUE",
                           help="exact=0.08 (exact-head share at most), auc_drop=0.01 (pose AUC@30 against the teacher "
                           "at least 1 - value), abs_rel=0.02 (depth AbsRel against the teacher at most); repeatable")
    calibrate.add_argument("--data", help="image folders to calibrate on (default: held-out synthetic scenes)")
    calibrate.add_argument("--samples", type=int, default=8)
    calibrate.add_argument("--views", type=int, default=8)
    calibrate.add_argument("--height", type=int, help="synthetic scenes only (default: the trained teacher's)")
    calibrate.add_argument("--width", type=int, help="synthetic scenes only (default: the trained teacher's)")
    calibrate.add_argument("--mean-fraction", type=float, default=0.5, help="share of heads mean-pooled at each point")
    calibrate.add_argument("--seed", type=int, default=4321, help="of the synthetic scenes")
    calibrate.add_argument("--device", default="cpu")
    calibrate.add_argument("--json", action="store_true")
    calibrate.set_defaults(func=_calibrate)

    teacher = commands.add_parser("teacher", help="train or show the small trained teachers (synthetic scenes)")
    teacher_kinds = teacher.add_subparsers(dest="action", metavar="ACTION")
    teacher_kinds.required = True
    from .teachers.config import TEACHER_NAMES

    train = teacher_kinds.add_parser("train", help="train a teacher twin on synthetic scenes (reproduces a shipped one)",
                                     description="Train a small twin of the backbone on synthetic scenes with exact "
                                     "ground truth; writes model.safetensors and card.json (held-out accuracy) to --out.")
    train.add_argument("--backbone", required=True, choices=list(TEACHER_NAMES))
    _run_arguments(train, "weights and card", "the card", "configuration overrides, e.g. train.steps=100")
    train.set_defaults(func=_teacher_train)
    show = teacher_kinds.add_parser("show", help="a teacher's card: configuration, training, held-out accuracy")
    show.add_argument("--backbone", required=True, choices=list(TEACHER_NAMES))
    show.add_argument("--weights", help="teacher folder (default: the shipped one)")
    show.add_argument("--json", action="store_true")
    show.set_defaults(func=_teacher_show)

    recipes = commands.add_parser("recipes", help="list or show the shipped recipes")
    recipes.add_argument("action", choices=["list", "show"])
    recipes.add_argument("name", nargs="?", default="demo")
    recipes.set_defaults(func=_recipes)

    bench = commands.add_parser("bench", help="measure speed against the original in the same run",
                                description="Full forward pass, original vs Prime, per frame count; `bench layer` "
                                "for one global-attention layer.")
    bench.add_argument("--backbone", choices=backbones)
    bench.add_argument("--weights", help="local checkpoint or teacher folder (default: the artifact's teacher, else "
                       "the shipped trained teacher, else the tiny configuration)")
    _preset_argument(bench)
    bench.add_argument("--artifact", help="trained artifact from `primeify convert` (routed policy)")
    bench.add_argument("--fractions", type=lambda t: _floats(t, 3), help="force the routing mix mean,surrogate,exact")
    bench.add_argument("--frames", type=_ints, default=[2, 4, 8], help="comma-separated frame counts")
    bench.add_argument("--height", type=int)
    bench.add_argument("--width", type=int)
    bench.add_argument("--min-tokens", type=_min_tokens, default="auto", help="exact attention below this many tokens per layer; auto: "
                       "calibrate it here (a row where routing is slower is re-timed with exact attention)")
    bench.add_argument("--warmup", type=int, default=3)
    bench.add_argument("--repeats", type=int, default=5)
    bench.add_argument("--device", default="cpu")
    bench.add_argument("--dtype", choices=["auto", "float32", "bfloat16"], default="auto",
                       help="auto: bfloat16 autocast on a GPU, float32 on the CPU")
    bench.add_argument("--no-flops", action="store_true", help="skip the FLOP count (one more forward per row)")
    bench.add_argument("--without", type=lambda t: [n for n in t.split(",") if n], default=[],
                       help="top-level heads to skip in both models, e.g. point_head,track_head for a MapAnything-style "
                       "VGGT (with --dtype bfloat16 on a GPU: aggregator in bf16, camera and depth heads only)")
    bench.add_argument("--json", action="store_true")
    bench.add_argument("--plot", help="write a latency plot to this PNG (needs matplotlib)")
    bench.set_defaults(func=_bench_model)
    bench_kinds = bench.add_subparsers(dest="kind", metavar="KIND")
    layer = bench_kinds.add_parser("layer", help="one global-attention layer: original, Prime (fixed fractions), floor",
                                   formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    layer.add_argument("--tokens", type=_ints, default=[2048, 8192], help="comma-separated token counts")
    layer.add_argument("--dim", type=int, default=1024)
    layer.add_argument("--heads", type=int, default=16)
    layer.add_argument("--fractions", type=lambda t: _floats(t, 3), default=(0.5, 0.42, 0.08),
                       help="head fractions mean,surrogate,exact")
    layer.add_argument("--qk-norm", action="store_true", help="per-head LayerNorm on q and k (as VGGT)")
    layer.add_argument("--rope", action="store_true", help="2-D RoPE on q and k (as VGGT, Pi3)")
    layer.add_argument("--warmup", type=int, default=1)
    layer.add_argument("--repeats", type=int, default=5)
    layer.add_argument("--device", default="cpu")
    layer.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32")
    layer.add_argument("--json", action="store_true", help="print JSON instead of a table")
    layer.set_defaults(func=_bench_layer)
    return parser


def _version() -> str:
    from . import __version__

    return __version__


def _configure_logging(verbose: bool) -> None:
    """Log records go to stderr, never to stdout where --json output goes: WARNING and above, INFO with --verbose.

    The libraries' records and Depth Anything 3's (its adapter routes upstream's print-based logger into `logging`).
    """
    logging.basicConfig(stream=sys.stderr, level=logging.INFO if verbose else logging.WARNING,
                        format="%(name)s: %(levelname)s: %(message)s")


def _check_inputs(args: argparse.Namespace) -> None:
    """What can be refused before any work: a backbone the CLI cannot build, --plot without matplotlib."""
    if getattr(args, "backbone", None) == "generic":
        from .adapters.generic import NO_BUILTIN_MODEL

        raise UsageError(f"--backbone generic: {NO_BUILTIN_MODEL}")
    if getattr(args, "plot", None):
        from .plots import pyplot

        try:
            pyplot()
        except ImportError as exc:
            raise UsageError(str(exc)) from None


def _interrupted(args: argparse.Namespace, argv: Sequence[str]) -> str:
    """One line for Ctrl-C: where the run stopped and, for the long runs, the command that continues it."""
    from .progress import open_bars

    bars = open_bars()
    for bar in bars:  # a terminal's bar ends its line; the plain lines say no more than the message below
        bar.close(summary=False)
    where = f"interrupted at {bars[-1].desc} step {bars[-1].n}/{bars[-1].total}" if bars else "interrupted"
    if args.func not in (_convert, _teacher_train):
        return where
    from .distill.checkpoint import latest_checkpoint

    checkpoint = latest_checkpoint(Path(args.out) / "train")
    if checkpoint is None:  # nothing to lose: the same command starts the run again (see primeify.runs)
        return f"{where}, before the first checkpoint; `{shlex.join(['primeify', *argv])}` starts the run again"
    words = ["primeify", *(word for word in argv if word not in ("--resume", "--overwrite")), "--resume"]
    return f"{where}; `{shlex.join(words)}` continues the run from {checkpoint.name}"


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = _build_parser()
    args = parser.parse_args(argv)
    _configure_logging(getattr(args, "verbose", False))
    from .errors import BackboneMismatchError, PrimeifyError
    from .processes import finish
    from .recipe import RecipeError

    try:
        _check_inputs(args)
        return finish(args.func(args))  # under a launcher every process leaves together
    except KeyboardInterrupt:
        print(f"primeify: {_interrupted(args, argv)}", file=sys.stderr)
        return 130
    except UsageError as exc:
        parser.exit(2, f"primeify: error: {exc}\n")
    except (RecipeError, BackboneMismatchError, FileExistsError, FileNotFoundError, ValueError, TypeError) as exc:
        print(f"primeify: error: {exc}", file=sys.stderr)  # bad input: usage, recipe, paths, weights
        return 2
    except (PrimeifyError, RuntimeError, OSError, ImportError) as exc:
        print(f"primeify: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
