#!/usr/bin/env bash
# The paper's claim on synthetic data, CPU-feasible: single-grasp (M = 1) against multi-hypothesis
# (M = 5) on the shape-wise split (unseen shape classes), and the demo checkpoint.
# Results: docs/experiment.md and docs/demo-model.md. About 45 minutes on 2 CPU cores.
set -euo pipefail
OUT=${1:-/tmp/graspbag-experiment}
mkdir -p "$OUT"

# 8 shape classes x 5 objects x 6 views = 240 images in Cornell's layout.
graspbag synth "$OUT/synth" --objects-per-class 5 --views 6 --seed 1 --force

# One CPU-feasible configuration for both models: ResNet-18 encoder cut after 3 stages (stride 16),
# 128 px input (64 px maps), 24 epochs, AdamW (SGD at the paper's rate does not leave the all-zero
# prediction from a random initialisation in CPU time), bf16 autocast, dropout 0.1 before the heads.
COMMON=(--split shape --backbone resnet18 --encoder-stages 3 --input-px 128 --epochs 24
        --batch-size 8 --optimizer adam --lr 1e-3 --weight-decay 1e-4 --sigma-across 2.0 --dropout 0.1
        --precision bf16 --device cpu --force)
for FOLD in 0 1; do  # shape-wise fold 0 holds out bar + disk, fold 1 box + ellipse
  graspbag train "$OUT/synth" -o "$OUT/m5-f$FOLD.pt" -M 5 --fold "$FOLD" "${COMMON[@]}"
  graspbag train "$OUT/synth" -o "$OUT/m1-f$FOLD.pt" -M 1 --fold "$FOLD" "${COMMON[@]}"
done

# Evaluation on each fold's test images (unseen shapes) with that fold's model, then the mean; both
# rankings are reported from the same predictions.
graspbag evaluate "$OUT/synth" --model "$OUT/m5-f0.pt" --model "$OUT/m5-f1.pt" --split shape --fold all --json "$OUT/m5.json" --device cpu
graspbag evaluate "$OUT/synth" --model "$OUT/m1-f0.pt" --model "$OUT/m1-f1.pt" --split shape --fold all --json "$OUT/m1.json" --device cpu
graspbag evaluate --oracle "$OUT/synth" --split shape --json "$OUT/oracle.json"

# A fresh synthetic set the models never saw (another seed), all classes.
graspbag synth "$OUT/unseen" --objects-per-class 2 --views 3 --seed 77 --force
graspbag evaluate "$OUT/unseen" --model "$OUT/m5-f0.pt" --whole --json "$OUT/m5-unseen.json" --device cpu
graspbag evaluate "$OUT/unseen" --model "$OUT/m1-f0.pt" --whole --json "$OUT/m1-unseen.json" --device cpu

# The demo checkpoint shipped in the package: the fold-0 M = 5 model, fp16, no training state.
graspbag export "$OUT/m5-f0.pt" -o graspbag/model/shipped/demo.pt --half --force \
    --label "synthetic-data demo weights, not for real robots"
