"""A tiny distillation run for the trainer tests: ``python train_tiny.py OUT [--resume latest] [--workers N]``.

Runs under one process or under ``torchrun --nproc_per_node 2`` (gloo), writes the final router
and surrogate weights to OUT/final.safetensors.
"""

import argparse
import sys
import time
from pathlib import Path

import torch
from safetensors.torch import save_file

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from helpers import GLOBAL_TARGETS, TinyAlternating  # noqa: E402

import primeify  # noqa: E402
from primeify.distill.trainer import Distiller  # noqa: E402
from primeify.pipeline.recipe import validate_recipe  # noqa: E402


class Tokens(torch.utils.data.Dataset):
    """Deterministic random "images" (here: token grids the tiny model takes directly)."""

    def __len__(self) -> int:
        return 8

    def __getitem__(self, i: int) -> dict:
        return {"images": torch.randn(2, 9, 32, generator=torch.Generator().manual_seed(i))}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("out")
    parser.add_argument("--resume")
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--target", default="both")
    parser.add_argument("--step-delay", type=float, default=0.0, help="seconds of sleep per forward (kill tests)")
    parser.add_argument("--workers", type=int, default=0, help="data loader processes per training process")
    args = parser.parse_args()
    torch.manual_seed(0)
    model = TinyAlternating().eval()
    # the default surrogate dropout (0.1): two processes must still train as one
    primeify.wrap(model, "generic", config={"targets": GLOBAL_TARGETS, "router_hidden": 8, "surrogate_hidden": 8})
    recipe = validate_recipe({"backbone": "generic", "distill": {
        "checkpoint_every": 2, "keep_checkpoints": 2,
        "stage1": {"epochs": 100, "max_steps": args.steps, "lr": 1e-2},
        "stage2": {"epochs": 100, "max_steps": args.steps // 2, "lr": 1e-3, "target": args.target}}})
    def forward(m: torch.nn.Module, x: torch.Tensor) -> dict:
        time.sleep(args.step_delay)
        return {"out": m(x)}

    distiller = Distiller(model, forward, Tokens(), recipe["distill"], args.out, batch_size=2, workers=args.workers)
    summaries = distiller.fit(resume=args.resume)
    if distiller.accelerator.is_main_process:
        weights = {n: p.detach().contiguous() for n, p in model.named_parameters() if ".router." in n or ".surrogate." in n}
        save_file(weights, str(Path(args.out) / "final.safetensors"))
        (Path(args.out) / "processes.txt").write_text(str(distiller.accelerator.num_processes))
        print({s.name: s.losses for s in summaries})


if __name__ == "__main__":
    main()
