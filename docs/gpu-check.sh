#!/usr/bin/env bash
# The one prepared GPU check of the run path, for a CUDA host: the model's forward-only
# speed, the pipeline against it with 1, 4 and 8 stage threads on the paper's model (batch 32), and a
# plain `graspbag run` on a generated recording. Figures go to $OUT (default /tmp/graspbag-gpu), one
# file per command; record the card's name (gpu.csv) beside them in the README.
#
#   bash docs/gpu-check.sh             # from the repository root, on the GPU host
#
# It installs the project first when graspbag is not importable (the host needs the package registry
# or a wheelhouse in PIP_FIND_LINKS: nothing is downloaded at run time otherwise).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-/tmp/graspbag-gpu}
mkdir -p "$OUT"
python3 -c "import graspbag, torch" 2>/dev/null || pip install -q -e .
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.csv"
python3 -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.__version__, torch.version.cuda)" | tee "$OUT/torch.txt"

# The paper-size model the pipeline bench ranks the maps of (cached; about a minute on a GPU).
export GRASPBAG_CACHE_DIR="$OUT/cache"
graspbag bench paper-model --device cuda 2>&1 | tail -n 2 | tee "$OUT/paper-model.txt"

graspbag bench model --device cuda --precision fp16 --batch-size 32 --json | tee "$OUT/model.txt"
graspbag bench pipeline --device cuda --precision fp16 --paper-model --batch-size 32 --frames 512 \
  --io-threads 1,4,8 --json | tee "$OUT/pipeline.txt"

python3 -c "from graspbag.bench.common import synthetic_recording; synthetic_recording('$OUT/in.mcap', 512)"
graspbag run "$OUT/in.mcap" -o "$OUT/run.graspbag.mcap" --model "$OUT/cache/paper-synth-m10.pt" \
  --device cuda --force 2>&1 | tail -n 20 | tee "$OUT/run.txt"
