"""Load artifacts in a fresh process and write down how they run (used by test_roundtrip.py in a child process).

    python roundtrip_driver.py JOBS.json

JOBS.json lists jobs ``{"artifact": DIR, "images": FILE, "out": PREFIX}``: the artifact is wrapped onto a new copy
of the teacher it was distilled from, run on the images (safetensors, key ``images``) under its own policy, under
``exact``, and unwrapped; PREFIX.json and PREFIX.safetensors take what `describe` reads off it.
"""

import json
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

import primeify
from primeify.adapters import get_adapter
from primeify.teachers.source import resolve_teacher


def describe(adapter, model, images: torch.Tensor) -> tuple[dict, dict[str, torch.Tensor]]:
    """How ``model`` runs now: per layer its policy, settings and plan, and its outputs (and modes) on ``images``."""
    layers = primeify.prime_layers(model)
    with torch.no_grad():
        outputs = adapter.forward(model, images)
    tensors = {f"out.{k}": v.clone() for k, v in outputs.items()}
    tensors.update({f"modes.{p}": layer.last_modes.contiguous() for p, layer in layers.items()})
    tensors.update({f"weight.{p}.{n}": t.detach().contiguous() for p, layer in layers.items()
                    for n, t in layer.prime_parameters().items()})
    state = {p: {"policy": repr(layer.policy), "thresholds": list(layer.thresholds), "probe_budget": layer.probe_budget,
                 "min_tokens": layer.min_tokens,
                 "static_plan": None if layer.static_plan is None else list(layer.static_plan.modes),
                 "config": layer.config.to_dict()} for p, layer in layers.items()}
    return state, tensors


def main(jobs_file: str) -> None:
    for job in json.loads(Path(jobs_file).read_text()):
        summary = json.loads((Path(job["artifact"]) / "summary.json").read_text())
        adapter = get_adapter(summary["backbone"])
        images = load_file(job["images"])["images"]
        model = primeify.wrap(resolve_teacher(adapter, record=summary["teacher"])[0], artifact=job["artifact"])
        state, tensors = describe(adapter, model, images)
        primeify.set_policy(model, "exact")
        with torch.no_grad():
            tensors.update({f"exact.{k}": v.clone() for k, v in adapter.forward(model, images).items()})
            tensors.update({f"unwrapped.{k}": v.clone() for k, v in adapter.forward(primeify.unwrap(model), images).items()})
        Path(job["out"] + ".json").write_text(json.dumps(state))
        save_file(tensors, job["out"] + ".safetensors")


if __name__ == "__main__":
    main(sys.argv[1])
