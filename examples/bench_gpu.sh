#!/usr/bin/env bash
# The GPU figures in one go (about 10 minutes on one H100): full-size VGGT (VGGT-1B's configuration, random weights:
# with the routing mix forced, speed does not depend on the weights), bf16, camera and depth heads only
# (MapAnything-style, points rebuilt from depth and cameras), only the layers the heads read kept (--lean), at 100,
# 300 and 500 frames of 392 x 518: original, Prime, its static plan, the floor of its mix, token merging alone and
# before Prime (one merge plan per 4 layers); then one global layer from 16k to 131k tokens, with its static plan.
set -euo pipefail
# The device machine reaches no network: install primeify from this tree with what is there (torch included).
python -m pip install -q --no-build-isolation --no-deps -e .
primeify bench --backbone vggt --size full --fractions 0.5,0.42,0.08 --device cuda --dtype bfloat16 \
  --frames 100,300,500 --without point_head --lean --merge 0.5 --merge-every 4 --static --min-tokens 0 --warmup 2 --repeats 3 --no-flops
primeify bench layer --device cuda --dtype bfloat16 --tokens 16384,32768,65536,131072 --qk-norm --rope \
  --dim 1024 --heads 16 --fractions 0.5,0.42,0.08 --static --warmup 2 --repeats 5
