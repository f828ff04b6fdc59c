#!/usr/bin/env bash
# The figures of docs/performance.md on this machine: one labelled JSON line per bench on stdout (each
# bench's JSON names the CPU, its torch capability and bf16 support in "machine"). About 15 minutes on
# two cores with bf16, longer in fp32; the paper-size model is trained once and cached first.
#   bash docs/perf.sh > perf.jsonl
set -euo pipefail
cd "$(dirname "$0")/.."
last() { tail -n 1; }
echo "ranking $(graspbag bench ranking --json --repeats 30 2>/dev/null | last)"
echo "ranking-noisy $(graspbag bench ranking --json --repeats 30 --noise 0.03 2>/dev/null | last)"
echo "model $(graspbag bench model --json --repeats 5 2>/dev/null | last)"
echo "model-fp32 $(graspbag bench model --json --repeats 3 --precision fp32 2>/dev/null | last)"
echo "model-bf16 $(graspbag bench model --json --repeats 3 --precision bf16 2>/dev/null | last)"
# every engine and precision (the [openvino] and [onnx] extras): bash docs/engines.sh has the full set
echo "model-engines $(graspbag bench model --json --repeats 3 --precision all --engine all 2>/dev/null | last)"
for i in 1 2 3; do
  echo "pipeline-$i $(graspbag bench pipeline --json --repeats 3 2>/dev/null | last)"
done
echo "pipeline-heatmaps-none $(graspbag bench pipeline --json --repeats 3 --heatmaps none 2>/dev/null | last)"
echo "pipeline-zstd $(graspbag bench pipeline --json --repeats 3 --compression zstd 2>/dev/null | last)"
graspbag bench paper-model >&2
for i in 1 2 3; do
  echo "paper-$i $(graspbag bench pipeline --json --paper-model --repeats 3 2>/dev/null | last)"
done
echo "precision $(graspbag bench precision --json 2>/dev/null | last)"
echo "fleet $(graspbag bench fleet --json 2>/dev/null | last)"
echo "startup $(graspbag bench startup --json 2>/dev/null | last)"
