#!/usr/bin/env bash
# A GPU benchmark in one go (under 8 minutes on one H100):
# a VGGT-1B-sized twin with random weights, bf16, MapAnything-style (aggregator in bf16, camera and
# depth heads only), forced mix 0.5/0.42/0.08, 100 and 300 frames at 518 px, original vs Prime.
set -euo pipefail
# The device machine reaches no network: install primeify from this tree with what is there (torch included).
python -m pip install -q --no-build-isolation --no-deps -e .
python - <<'PY'
import json, torch, primeify
from primeify.adapters import get_adapter
from primeify.bench import bench_model, format_model_bench
from primeify.twins.vggt import VGGT

adapter = get_adapter("vggt")
model = VGGT(img_size=518).eval().cuda()          # full size: 24 global blocks, 16 heads of 64
model.point_head = model.track_head = None          # MapAnything-style: camera and depth heads only
primeify.wrap(model, "vggt")
primeify.set_policy(model, "fixed", fractions=(0.5, 0.42, 0.08))
rows = bench_model(adapter.forward, model, [100, 300], height=392, width=518,
                   tokens_per_frame=adapter.tokens_per_frame(392, 518), device="cuda", dtype=torch.bfloat16,
                   measure_flops=False)
print(format_model_bench(rows))
print(json.dumps([r.to_dict() for r in rows]))
PY
