#!/usr/bin/env bash
# The figures of docs/int8.md: int8 against fp32 in quality (graspbag bench precision: top-1 agreement and
# evaluation accuracy, on a synthetic set, the shipped fixture, a generated recording and the real
# Cornell sample) and in speed (bench model and bench pipeline time every precision in one run).
# One labelled JSON line per step on stdout. Usage: bash docs/int8.sh [SCRATCH_DIR [CORNELL_DIR]] > int8.jsonl
# CORNELL_DIR: real Cornell images (the real-image rows are skipped, saying so, without it).
set -euo pipefail
cd "$(dirname "$0")/.."
dir=${1:-/tmp/graspbag-int8}
mkdir -p "$dir"
sample=${2:-}
last() { tail -n 1; }
# Calibration images: a synthetic set of its own (seed 91) for the demo model; for the real-image model
# the real sample, which is also what it is evaluated on (ranges only: no labels are used).
graspbag synth "$dir/calib" --objects-per-class 2 --views 2 --seed 91 --force > /dev/null
graspbag export demo -o "$dir/demo-int8.pt" --int8 --calibrate "$dir/calib" --force >&2
echo "quality-demo $(graspbag bench precision --precision int8 --model "$dir/demo-int8.pt" --json 2>/dev/null | last)"
if [ -n "$sample" ] && [ -d "$sample" ]; then
  graspbag export cornell-sample -o "$dir/cornell-int8.pt" --int8 --calibrate "$sample" --force >&2
  echo "quality-cornell-sample $(graspbag bench precision --precision int8 --model "$dir/cornell-int8.pt" --data "$sample" --generated-frames 0 --json 2>/dev/null | last)"
else
  echo "no Cornell directory given: the real-image rows are skipped" >&2
fi
echo "model $(graspbag bench model --precision all --json --repeats 3 2>/dev/null | last)"
echo "pipeline-demo $(graspbag bench pipeline --precision all --model "$dir/demo-int8.pt" --json --repeats 2 2>/dev/null | last)"
echo "pipeline-paper $(graspbag bench pipeline --precision all --paper-model --json --repeats 2 --frames 32 2>/dev/null | last)"
echo "startup-int8 $(graspbag bench startup --model "$dir/demo-int8.pt" --json 2>/dev/null | last)"
