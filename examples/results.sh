#!/usr/bin/env bash
# Regenerate every table and figure of README.md and docs/ from the shipped trained teachers (vggt-s, pi3-s).
#
#   bash examples/results.sh          # everything (about an hour on 2 CPU cores; the 64k-token layer sweep is most of it)
#   bash examples/results.sh fidelity # only the two demo conversions and README's fidelity tables (a few minutes)
#   bash examples/results.sh tables   # only render docs/results/fidelity-*.md from the eval JSON already there
#
# Run it from the repository root in the project's virtual environment. Each output goes to docs/results/<name>.txt
# (or .json, .md); compare them with the tables in README.md and docs/ (`git diff docs/results` after a rerun).
# Timings depend on the machine: compare the ratios in a row, not seconds across machines.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=docs/results
mkdir -p "$OUT" runs
what=${1:-all}

# out NAME CMD...: CMD's stdout into docs/results/NAME, its stderr (progress, warnings) on the terminal.
out() {
  local name=$1
  shift
  echo "== $name: $*" >&2
  "$@" > "$OUT/$name"
}

# both NAME CMD...: stdout and stderr together into docs/results/NAME (a conversion's summary and its progress lines).
both() {
  local name=$1
  shift
  echo "== $name: $*" >&2
  "$@" > "$OUT/$name" 2>&1
}

# The compact fidelity table of README.md, from `primeify eval ... --views 4,8,16,32 --json`.
render() {
  python - "$@" <<'EOF'
import json
import sys

source, command = sys.argv[1:3]
table = json.load(open(source))
teacher = {views: rows["teacher"]["vs_ground_truth"] for views, rows in table["views"].items()}
lines = [f"`{command}`", "",
         "| views | row | mean / strided / surr. / exact % | cost | AbsRel (teacher) | AUC@30 (teacher) | AUC@30 vs teacher |",
         "| --- | --- | --- | --- | --- | --- | --- |"]
for views, rows in table["views"].items():
    t = teacher[views]
    for name in table["rows"]:
        if name == "teacher":
            continue
        r = rows[name]
        m, gt, te = r["mix"], r["vs_ground_truth"], r["vs_teacher"]
        mix = " / ".join(f"{100 * m[k]:.0f}" for k in ("mean", "strided", "surrogate")) + f" / {100 * m['exact']:.1f}"
        lines.append(f"| {views} | {name} | {mix} | {r['cost']:.2f} | {gt['abs_rel']:.3f} ({t['abs_rel']:.3f}) | "
                     f"{gt['auc@30']:.3f} ({t['auc@30']:.3f}) | {te['auc@30']:.3f} |")
print("\n".join(lines))
EOF
}

tables() {
  render "$OUT/eval-vggt.json" "primeify eval --backbone vggt --artifact runs/demo --views 4,8,16,32 --samples 8 --json" \
    > "$OUT/fidelity-vggt.md"
  render "$OUT/eval-pi3.json" "primeify eval --backbone pi3 --artifact runs/demo-pi3 --views 4,8,16,32 --samples 8 --json" \
    > "$OUT/fidelity-pi3.md"
}

fidelity() {
  # README, "What it reaches today": the demo conversions (probe criterion, 25 % exact heads) and their tables.
  both convert-vggt.txt primeify convert --backbone vggt --out runs/demo --overwrite
  both convert-pi3.txt primeify convert --backbone pi3 --out runs/demo-pi3 --overwrite
  out eval-vggt.json primeify eval --backbone vggt --artifact runs/demo --views 4,8,16,32 --samples 8 --json
  out eval-pi3.json primeify eval --backbone pi3 --artifact runs/demo-pi3 --views 4,8,16,32 --samples 8 --json
  tables
}

case "$what" in
  tables) tables; exit 0 ;;
  fidelity) fidelity; exit 0 ;;
  all) fidelity ;;
  *) echo "usage: bash examples/results.sh [all|fidelity|tables]" >&2; exit 2 ;;
esac

# docs/teachers.md: each teacher's card (configuration, training, held-out table, attention structure), its held-out
# accuracy measured again, and where its depth error lies.
out card-vggt.txt primeify teacher show --backbone vggt
out card-pi3.txt primeify teacher show --backbone pi3
out teacher-vggt.txt primeify eval --backbone vggt
out teacher-pi3.txt primeify eval --backbone pi3
out breakdown-vggt.txt primeify teacher show --backbone vggt --depth-breakdown --views 8
out breakdown-pi3.txt primeify teacher show --backbone pi3 --depth-breakdown --views 8

# docs/criteria.md: what making each head cheap costs (mean pooling, then the strided mode), beside the criteria and
# their Spearman correlations, on today's demo artifacts.
out analyze-vggt-mean.txt primeify analyze --backbone vggt --artifact runs/demo --samples 4 --views 8 --seed 4321 \
  --modes mean --rows 16
out analyze-vggt-strided.txt primeify analyze --backbone vggt --artifact runs/demo --samples 4 --views 8 --seed 4321 \
  --modes strided --rows 16
out analyze-pi3-mean.txt primeify analyze --backbone pi3 --artifact runs/demo-pi3 --samples 4 --views 8 --seed 4321 \
  --modes mean --rows 16
out analyze-pi3-strided.txt primeify analyze --backbone pi3 --artifact runs/demo-pi3 --samples 4 --views 8 --seed 4321 \
  --modes strided --rows 16

# docs/criteria.md: a static plan that spends the exact heads where the measured damage is largest, on a copy of the
# demo artifact (calibrate writes the plan into the artifact it is given).
rm -rf runs/demo-static && cp -r runs/demo runs/demo-static
out calibrate-static-vggt.txt primeify calibrate --backbone vggt --artifact runs/demo-static --static --by damage \
  --static-views 8 --samples 4
out eval-static-vggt.json primeify eval --backbone vggt --artifact runs/demo-static --views 8,16 --samples 8 --json

# docs/speed.md: the trained teacher's whole forward pass under today's demo artifact.
out bench-demo.txt primeify bench --backbone vggt --artifact runs/demo --frames 8,32,128 --no-flops

# docs/merging.md: token merging on the trained teacher, one merge plan per 3 layers.
out merge-vggt.txt primeify eval --backbone vggt --artifact runs/demo --views 8 --merge 0.5 --merge-every 3 --samples 4

# docs/speed.md: one global layer of the real size (dim 1024, 16 heads, mix 8 / 7 / 1) from 1k to 64k tokens, with
# docs/layer_scaling.png where matplotlib is installed (pip install 'primeify[plots]').
if python -c "import matplotlib" 2>/dev/null; then
  out bench-layer.txt primeify bench layer --tokens 1024,2048,4096,8192,16384,32768,65536 --repeats 1 \
    --plot docs/layer_scaling.png
else
  echo "matplotlib is not installed: docs/layer_scaling.png is left as it is" >&2
  out bench-layer.txt primeify bench layer --tokens 1024,2048,4096,8192,16384,32768,65536 --repeats 1
fi
out bench-layer-static.txt primeify bench layer --tokens 16384,32768 --qk-norm --static --repeats 3
# docs/speed.md: the probe criterion's mix and the paper's at 8 and 32 frames of 518 x 518 (1374 tokens a frame).
out bench-layer-probe.txt primeify bench layer --tokens 10992,43968 --qk-norm --rope --fractions 0.28,0,0.25,0.47 --probe \
  --warmup 0 --repeats 1
out bench-layer-paper.txt primeify bench layer --tokens 10992,43968 --qk-norm --rope --fractions 0.5,0.42,0.08 \
  --warmup 0 --repeats 1
# docs/speed.md: the whole of VGGT-1B's configuration at 8 frames, the probe's mix and the paper's.
out bench-full-probe-mix.txt primeify bench --backbone vggt --size full --fractions 0.28,0,0.25,0.47 --frames 8 \
  --warmup 1 --repeats 1 --min-tokens 0 --no-flops --no-memory
out bench-full-paper-mix.txt primeify bench --backbone vggt --size full --fractions 0.5,0.42,0.08 --frames 8 \
  --warmup 1 --repeats 1 --min-tokens 0 --no-flops --no-memory

# docs/speed.md: VGGT-1B's configuration with random weights (the mix forced: speed does not depend on the weights).
out bench-full.txt primeify bench --backbone vggt --size full --fractions 0.5,0.42,0.08 --frames 2,4,8 \
  --merge 0.5 --merge-every 4 --static --warmup 1 --repeats 1 --no-flops --no-memory
out bench-full-repeat.txt primeify bench --backbone vggt --size full --fractions 0.5,0.42,0.08 --frames 4,8 \
  --merge 0.5 --merge-every 4 --static --warmup 1 --repeats 2 --min-tokens 0 --no-flops --no-memory
out bench-memory.txt primeify bench --backbone vggt --size full --fractions 0.5,0.42,0.08 --frames 8,16,32 \
  --memory-only --lean

echo "done: outputs in $OUT/" >&2
