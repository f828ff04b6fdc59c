#!/usr/bin/env bash
# The figures of docs/int8.md and the engines table of docs/performance.md: every engine (fused, openvino,
# onnxruntime) at every precision this CPU has, in speed (bench model on the paper FCRN, bench pipeline on
# both shipped models, --tta 8) and int8 against fp32 in quality (bench precision: top-1 agreement and
# evaluation accuracy on the real Cornell sample, the fixture and a synthetic set). One labelled JSON line
# per step on stdout. Needs the openvino and onnx extras.
# Usage: bash docs/engines.sh [SCRATCH_DIR [CORNELL_DIR]] > engines.jsonl
set -euo pipefail
cd "$(dirname "$0")/.."
dir=${1:-/tmp/graspbag-engines}
mkdir -p "$dir"
sample=${2:-}
last() { tail -n 1; }
# int8 networks: the demo model calibrated on a synthetic set of its own (seed 91); the real-image model on
# the real sample (ranges only: no labels are used), which is also what its quality is measured on.
graspbag synth "$dir/calib" --objects-per-class 2 --views 2 --seed 91 --force > /dev/null
graspbag export demo -o "$dir/demo-int8.pt" --int8 --calibrate "$dir/calib" --force >&2
echo "quality-demo $(graspbag bench precision --precision int8 --model "$dir/demo-int8.pt" --json 2>/dev/null | last)"
if [ -n "$sample" ] && [ -d "$sample" ]; then
  graspbag export cornell-sample -o "$dir/cornell-int8.pt" --int8 --calibrate "$sample" --force >&2
  echo "quality-cornell-sample $(graspbag bench precision --precision int8 --model "$dir/cornell-int8.pt" --data "$sample" --generated-frames 0 --json 2>/dev/null | last)"
  cornell="$dir/cornell-int8.pt"
else
  echo "no Cornell directory given: the real-image rows are skipped; cornell-sample is calibrated on the synthetic set" >&2
  graspbag export cornell-sample -o "$dir/cornell-int8.pt" --int8 --calibrate "$dir/calib" --force >&2
  cornell="$dir/cornell-int8.pt"
fi
echo "model-paper $(graspbag bench model --precision all --engine all --json --repeats 5 2>/dev/null | last)"
echo "pipeline-demo $(graspbag bench pipeline --precision all --engine all --model "$dir/demo-int8.pt" --json --repeats 2 --io-threads 1 2>/dev/null | last)"
echo "pipeline-cornell-x4 $(graspbag bench pipeline --precision all --engine all --model "$cornell" --json --repeats 2 --io-threads 1 2>/dev/null | last)"
echo "pipeline-cornell-x8 $(graspbag bench pipeline --precision all --engine all --model "$cornell" --tta 8 --json --repeats 1 --io-threads 1 --frames 32 2>/dev/null | last)"
echo "startup-openvino $(graspbag bench startup --engine openvino --json 2>/dev/null | last)"
echo "startup-int8 $(graspbag bench startup --model "$dir/demo-int8.pt" --precision int8 --json 2>/dev/null | last)"
