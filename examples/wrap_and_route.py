"""Wrap a model, route its global heads, and see where they went.

    python examples/wrap_and_route.py

Uses primeify's small trained VGGT teacher so that it runs anywhere; with the real model, build it
as usual (e.g. ``VGGT.from_pretrained(...)``) and the rest is the same.
"""

import torch

import primeify
from primeify.adapters import get_adapter
from primeify.data import SyntheticScenes
from primeify.teachers import load_teacher, shipped_teacher_dir

adapter = get_adapter("vggt")
model, card = load_teacher(shipped_teacher_dir("vggt"), "vggt")  # or your own upstream VGGT / Pi3 / DA3 / VGGT-Omega
print(primeify.format_inspection(primeify.inspect(model)))

# Scenes like the teacher's training ones, at the image size it was trained at (its card's): it saw no other.
height, width = card["config"]["data"]["height"], card["config"]["data"]["width"]
images = SyntheticScenes(1, 8, height, width, seed=5)[0]["images"][None]  # (batch, views, 3, H, W) in [0, 1]
with torch.no_grad():
    before = adapter.forward(model, images)

primeify.wrap(model)  # detected as VGGT; policy "exact": the same function as before
with torch.no_grad():
    same = adapter.forward(model, images)
print("exact policy, max difference:", max(float((same[k] - before[k]).abs().max()) for k in before))

# Untrained routers: force a mix (for speed measurements) instead of thresholds.
primeify.set_policy(model, "fixed", fractions=(0.5, 0.42, 0.08))
with torch.no_grad():
    adapter.forward(model, images)
print(primeify.format_routing_report(primeify.routing_report(model)))

primeify.unwrap(model)  # the original modules, the very same objects
