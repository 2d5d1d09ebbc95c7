"""`primeify bench` (the full model) and `primeify bench layer` (one layer): speed against the original."""

from __future__ import annotations

import argparse
import json
from typing import Any

from .common import UsageError, floats, ints, merge_arguments, min_tokens_arg, model_arguments

__all__ = ["add_parser", "run", "run_layer"]


def _settings(args: argparse.Namespace) -> dict[str, Any]:
    """`prepare_bench`'s keyword arguments from the command line (JSON-able: the memory probe gets them too)."""
    return {"backbone": args.backbone, "weights": args.weights, "artifact": args.artifact, "size": args.size,
            "preset": args.preset, "fractions": list(args.fractions) if args.fractions else None,
            # auto: route at every length, and the bench's own rows find where it pays (`calibrated_min_tokens`)
            "min_tokens": 0 if args.min_tokens == "auto" else int(args.min_tokens), "without": args.without,
            "device": args.device, "height": args.height, "width": args.width}


def _cpu_memory_probe(settings: dict[str, Any], dtype: str, lean: bool) -> Any:
    """Peak memory of a row's variant in a fresh process, with that row's gate (routed or not)."""
    import torch

    from ..bench.peak import peak_in_subprocess

    def probe(row: Any, which: str) -> int | None:
        gate = settings["min_tokens"] if row.routed else row.tokens + 1
        return peak_in_subprocess({**settings, "min_tokens": gate}, row.frames, which, dtype, lean,
                                  threads=torch.get_num_threads())

    return probe


def _dtypes(text: str) -> list[str]:
    names = [t for t in text.split(",") if t]
    bad = [n for n in names if n not in ("auto", "float32", "bfloat16")]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"expected auto, float32 or bfloat16 (comma-separated), got {text!r}")
    return names


def run(args: argparse.Namespace) -> int:
    import torch

    from ..bench import bench_model, format_model_bench
    from ..bench.dtype import resolve_dtype
    from ..bench.model import calibrated_min_tokens
    from ..bench.setup import BenchSetupError, prepare_bench

    if args.backbone is None:
        raise UsageError("bench needs --backbone NAME (or `bench layer` for a single layer)")
    if args.size is not None and args.fractions is None:
        raise UsageError("--size builds random weights, so trained routers cannot apply: force the mix with "
                         "--fractions m,s,e (e.g. 0.5,0.42,0.08, the paper's)")
    settings = _settings(args)
    if args.memory_only:
        return _memory_only(args, settings)
    try:
        bench = prepare_bench(**settings)
    except BenchSetupError as exc:  # other errors (a checkpoint that cannot be read, ...) are reported as such
        raise UsageError(str(exc)) from None
    calibrate = args.min_tokens == "auto"
    cpu = torch.device(args.device).type == "cpu"
    if not args.json:
        print(f"{args.backbone} ({bench.description}), {bench.height}x{bench.width}, {args.device}, "
              f"{torch.get_num_threads()} threads; {bench.mode}")
        if args.size is not None:
            print("random weights: outputs are meaningless; with the mix forced, speed does not depend on the weights")
    rows, report = [], []
    for name in args.dtype:  # e.g. float32,bfloat16: one table each
        dtype, why = resolve_dtype(name, args.device)
        dtype_name = str(dtype).removeprefix("torch.")
        probe = _cpu_memory_probe(settings, dtype_name, args.lean) if cpu and not args.no_memory else None
        if not args.json:
            print(f"\n{dtype_name} ({why})\n{format_model_bench([], merging=args.merge is not None, static=args.static)}",
                  flush=True)
        forward = bench.adapter.lean_forward if args.lean else bench.adapter.forward
        runs = bench_model(forward, bench.model, args.frames, height=bench.height, width=bench.width,
                           tokens_per_frame=bench.adapter.tokens_per_frame(bench.height, bench.width),
                           warmup=args.warmup, repeats=args.repeats, device=args.device, dtype=dtype,
                           measure_flops=not args.no_flops, measure_memory=not args.no_memory, memory_probe=probe,
                           calibrate=calibrate, merge=args.merge, merge_every=args.merge_every, static=args.static,
                           special_tokens=bench.adapter.special_tokens,
                           log=None if args.json else (lambda row: print(
                               format_model_bench([row], header=False, merging=args.merge is not None, static=args.static),
                               flush=True)))
        gate = calibrated_min_tokens(runs) if calibrate else int(args.min_tokens)
        rows += runs
        report.append({"dtype": dtype_name, "why": why, "min_tokens": gate})
        if not args.json and calibrate:
            print(f"min_tokens calibrated: routing pays from {gate} tokens on (surgery.min_tokens={gate}); rows below "
                  "run exact attention" if gate else "min_tokens calibrated: routing paid at no measured frame count; "
                  "all rows ran exact attention")
    if args.json:
        print(json.dumps({"backbone": args.backbone, "model": bench.description, "mode": bench.mode,
                          "height": bench.height, "width": bench.width, "device": args.device,
                          "threads": torch.get_num_threads(), "min_tokens_calibrated": calibrate, "dtypes": report,
                          "rows": [r.to_dict() for r in rows]}, indent=2))
    else:
        print("\nlimit: the speedup with every Prime layer at its floor (q/k/v, the exact heads, the projection) at the "
              "mix Prime used; of limit: Prime's share of it" + (f"; merge / both: speedups of token merging at ratio "
              f"{args.merge} alone / before Prime (effective ratio {rows[-1].merge_ratio}, one plan per "
              f"{args.merge_every} layer{'s' if args.merge_every > 1 else ''})" if args.merge is not None
              and rows else "") + ("; static: Prime frozen to the modes it routed each row's input to" if args.static
                                   else "") + ("; memory: peak above the weights, one fresh "
                                                                  "process per figure" if cpu and not args.no_memory else ""))
    if args.plot:
        from .plots import plot_latency

        plot_latency(rows, args.plot, args.backbone)
    return 0


def _memory_only(args: argparse.Namespace, settings: dict[str, Any]) -> int:
    """`bench --memory-only`: peak memory against frames, original and Prime, as far as the machine allows."""
    import torch

    from ..bench.dtype import resolve_dtype
    from ..bench.peak import format_memory_curve, memory_curve

    if torch.device(args.device).type != "cpu":
        raise UsageError("--memory-only measures the CPU's resident memory; on a GPU every bench row has peak memory")
    dtype, why = resolve_dtype(args.dtype[0], args.device)
    dtype_name = str(dtype).removeprefix("torch.")
    if not args.json:
        print(f"{args.backbone}, {dtype_name} ({why}), {torch.get_num_threads()} threads"
              f"{', lean' if args.lean else ''}: peak memory of one forward above the weights, a fresh process per "
              f"figure; '-': the process failed (out of memory) or a smaller count already did")
        print(format_memory_curve([]), flush=True)
    rows = memory_curve(settings, args.frames, dtype_name, args.lean, threads=torch.get_num_threads(),
                        log=None if args.json else lambda row: print(format_memory_curve([row], header=False), flush=True))
    if args.json:
        print(json.dumps({"backbone": args.backbone, "dtype": dtype_name, "lean": args.lean, "rows": rows}, indent=2))
    return 0


def run_layer(args: argparse.Namespace) -> int:
    import torch

    from ..bench import bench_layer, format_layer_bench
    from ..bench.layer import crossover, loglog_slopes

    if args.dim % args.heads:
        raise UsageError(f"--dim {args.dim} is not divisible by --heads {args.heads}")
    if args.repeats < 1 or args.warmup < 0:
        raise UsageError(f"--repeats must be >= 1 and --warmup >= 0, got {args.repeats} and {args.warmup}")
    if args.plot:
        from .plots import pyplot

        pyplot()  # without matplotlib, fail now rather than after the sweep
    dtype = {"float32": torch.float32, "bfloat16": torch.bfloat16}[args.dtype]
    columns = {"static": args.static, "compiled": args.compile, "probe": args.probe}
    if not args.json:
        print(format_layer_bench([], **columns), flush=True)
    results = bench_layer(args.tokens, dim=args.dim, heads=args.heads, fractions=args.fractions, qk_norm=args.qk_norm,
                          rope=args.rope, warmup=args.warmup, repeats=args.repeats, device=args.device, dtype=dtype,
                          static=args.static, compile=args.compile, probe=args.probe,
                          log=None if args.json else (lambda r: print(format_layer_bench([r], header=False, **columns),
                                                                      flush=True)))
    point, slopes = crossover(results), loglog_slopes(results)
    if args.json:
        print(json.dumps({"device": args.device, "threads": torch.get_num_threads(), "fractions": args.fractions,
                          "crossover_tokens": point, "loglog_slopes": slopes, "results": [r.to_dict() for r in results]},
                         indent=2))
    else:
        print(f"\n{args.device}, {torch.get_num_threads()} threads, {args.dtype}; median of {args.repeats} after "
              f"{args.warmup} warm-up; floor = q/k/v of all heads (with their norm and RoPE) + exact heads only + proj")
        print("log-log slope over the sweep (1: linear in the tokens, 2: quadratic): "
              + ", ".join(f"{name} {'-' if slope is None else f'{slope:.2f}'}" for name, slope in slopes.items()))
        print(f"crossover: Prime is faster from {point} tokens on (set surgery.min_tokens={point})" if point else
              "crossover: Prime is not faster at any measured token count; measure longer sequences")
    if args.plot:
        from .plots import plot_layer_scaling

        plot_layer_scaling(results, args.plot)
    return 0


def add_parser(commands: Any, backbones: list[str]) -> None:
    bench = commands.add_parser("bench", help="measure speed against the original in the same run",
                                description="Full forward pass, original vs Prime, per frame count; `bench layer` "
                                "for one global-attention layer.")
    model_arguments(bench, backbones, "local checkpoint or teacher folder (default: the artifact's teacher, else "
                    "the shipped trained teacher, else the tiny configuration)", required=False)
    bench.add_argument("--artifact", help="trained artifact from `primeify convert` (routed policy)")
    bench.add_argument("--size", help="a published configuration with random weights, for speed without a checkpoint: "
                       "full (every backbone's flagship) or another of the backbone's sizes; needs --fractions")
    bench.add_argument("--fractions", type=floats, help="force the routing mix mean,surrogate,exact[,strided]")
    bench.add_argument("--frames", type=ints, default=[2, 4, 8], help="comma-separated frame counts")
    bench.add_argument("--height", type=int)
    bench.add_argument("--width", type=int)
    bench.add_argument("--min-tokens", type=min_tokens_arg, default="auto",
                       help="exact attention below this many tokens per layer; auto: "
                       "calibrate it here (a row where routing is slower is re-timed with exact attention)")
    bench.add_argument("--warmup", type=int, default=3)
    bench.add_argument("--repeats", type=int, default=5)
    bench.add_argument("--device", default="cpu")
    bench.add_argument("--dtype", type=_dtypes, default=["auto"],
                       help="auto, float32 or bfloat16, or several comma-separated (a table each); auto: bfloat16 "
                       "autocast on a GPU and on CPUs that run it natively (AMX, AVX512-BF16), else float32")
    bench.add_argument("--no-flops", action="store_true", help="skip the FLOP count (one more forward per row)")
    bench.add_argument("--no-memory", action="store_true",
                       help="skip peak memory (on the CPU two fresh processes per row, each building the model)")
    bench.add_argument("--without", type=lambda t: [n for n in t.split(",") if n], default=[],
                       help="top-level heads to skip in both models, e.g. point_head,track_head for a MapAnything-style "
                       "VGGT (with --dtype bfloat16 on a GPU: aggregator in bf16, camera and depth heads only)")
    merge_arguments(bench, "also time (the effective ratio is printed)")
    bench.add_argument("--static", action="store_true",
                       help="also time Prime with each layer frozen to the modes it routed the row's input to (a static "
                       "plan, as `calibrate --static` writes: no routing decision)")
    bench.add_argument("--lean", action="store_true",
                       help="keep only the intermediate layers the heads read, in both models (VGGT: 5 of 24); "
                       "backbones that keep nothing else run as usual")
    bench.add_argument("--memory-only", action="store_true",
                       help="only peak memory against --frames, original and Prime, one fresh process per figure, as "
                       "far as the machine allows (CPU; the first --dtype)")
    bench.add_argument("--json", action="store_true")
    bench.add_argument("--plot", help="write a latency plot to this PNG (needs matplotlib)")
    bench.set_defaults(func=run)
    bench_kinds = bench.add_subparsers(dest="kind", metavar="KIND")
    layer = bench_kinds.add_parser("layer", help="one global-attention layer: original, Prime (fixed fractions), floor",
                                   formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    layer.add_argument("--tokens", type=ints, default=[2048, 8192], help="comma-separated token counts")
    layer.add_argument("--dim", type=int, default=1024)
    layer.add_argument("--heads", type=int, default=16)
    layer.add_argument("--fractions", type=floats, default=(0.5, 0.42, 0.08),
                       help="head fractions mean,surrogate,exact[,strided]")
    layer.add_argument("--qk-norm", action="store_true", help="per-head LayerNorm on q and k (as VGGT)")
    layer.add_argument("--rope", action="store_true", help="2-D RoPE on q and k (as VGGT, Pi3)")
    layer.add_argument("--warmup", type=int, default=1, help="untimed calls of each variant per token count")
    layer.add_argument("--repeats", type=int, default=5, help="timed calls of each variant per token count (median); "
                       "1 keeps a sweep to 64k tokens on a CPU within reach (the original alone takes minutes there)")
    layer.add_argument("--static", action="store_true", help="also time the mix as a static plan (no routing decision)")
    layer.add_argument("--compile", action="store_true",
                       help="also time that static layer under torch.compile (one graph without --rope; compiled per "
                       "token count before the timed calls)")
    layer.add_argument("--probe", action="store_true", help="also time the probe criterion (mean pooling and the strided "
                       "mode, its budget set per token count to the same exact share): its rows' cost included")
    layer.add_argument("--device", default="cpu")
    layer.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32")
    layer.add_argument("--json", action="store_true", help="print JSON instead of a table")
    layer.add_argument("--plot", help="write a log-log plot of seconds against tokens to this PNG (needs matplotlib)")
    layer.set_defaults(func=run_layer)
