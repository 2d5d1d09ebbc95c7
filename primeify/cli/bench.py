"""`primeify bench` (the full model) and `primeify bench layer` (one layer): speed against the original."""

from __future__ import annotations

import argparse
import json
from typing import Any

from .common import UsageError, adapter_for, floats, ints, min_tokens_arg, model_arguments, teacher_for

__all__ = ["add_parser", "run", "run_layer"]


def run(args: argparse.Namespace) -> int:
    import torch

    from .. import prime_layers, set_policy, wrap
    from ..bench import bench_model, format_model_bench
    from ..bench.model import calibrated_min_tokens

    if args.backbone is None:
        raise UsageError("bench needs --backbone NAME (or `bench layer` for a single layer)")
    if (args.artifact is None) == (args.fractions is None):
        raise UsageError("give exactly one of --artifact DIR (trained routers) or --fractions m,s,e (forced routing mix)")
    adapter = adapter_for(args)
    model, teacher = teacher_for(adapter, args.weights, args.artifact)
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
            layer.set_min_tokens(int(args.min_tokens))
    height, width = args.height, args.width
    if height is None or width is None:  # the backbone's default, a trained teacher's own, or 4 x 4 patches
        if teacher["kind"] == "checkpoint":
            if adapter.default_resolution is None:
                raise UsageError(f"--backbone {args.backbone} has no default resolution: pass --height and --width")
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
        from ..plots import plot_latency

        plot_latency(rows, args.plot, args.backbone)
    return 0


def run_layer(args: argparse.Namespace) -> int:
    import torch

    from ..bench import bench_layer, format_layer_bench
    from ..bench.layer import crossover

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


def add_parser(commands: Any, backbones: list[str]) -> None:
    bench = commands.add_parser("bench", help="measure speed against the original in the same run",
                                description="Full forward pass, original vs Prime, per frame count; `bench layer` "
                                "for one global-attention layer.")
    model_arguments(bench, backbones, "local checkpoint or teacher folder (default: the artifact's teacher, else "
                    "the shipped trained teacher, else the tiny configuration)", required=False)
    bench.add_argument("--artifact", help="trained artifact from `primeify convert` (routed policy)")
    bench.add_argument("--fractions", type=lambda t: floats(t, 3), help="force the routing mix mean,surrogate,exact")
    bench.add_argument("--frames", type=ints, default=[2, 4, 8], help="comma-separated frame counts")
    bench.add_argument("--height", type=int)
    bench.add_argument("--width", type=int)
    bench.add_argument("--min-tokens", type=min_tokens_arg, default="auto",
                       help="exact attention below this many tokens per layer; auto: "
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
    bench.set_defaults(func=run)
    bench_kinds = bench.add_subparsers(dest="kind", metavar="KIND")
    layer = bench_kinds.add_parser("layer", help="one global-attention layer: original, Prime (fixed fractions), floor",
                                   formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    layer.add_argument("--tokens", type=ints, default=[2048, 8192], help="comma-separated token counts")
    layer.add_argument("--dim", type=int, default=1024)
    layer.add_argument("--heads", type=int, default=16)
    layer.add_argument("--fractions", type=lambda t: floats(t, 3), default=(0.5, 0.42, 0.08),
                       help="head fractions mean,surrogate,exact")
    layer.add_argument("--qk-norm", action="store_true", help="per-head LayerNorm on q and k (as VGGT)")
    layer.add_argument("--rope", action="store_true", help="2-D RoPE on q and k (as VGGT, Pi3)")
    layer.add_argument("--warmup", type=int, default=1)
    layer.add_argument("--repeats", type=int, default=5)
    layer.add_argument("--device", default="cpu")
    layer.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32")
    layer.add_argument("--json", action="store_true", help="print JSON instead of a table")
    layer.set_defaults(func=run_layer)
