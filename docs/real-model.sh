#!/usr/bin/env bash
# Training recipes for small real data, compared by object-wise cross-validation on the real Cornell
# sample (50 images, 14 objects: the images of one object are never on both sides), then the shipped
# cornell-sample model: the best recipe trained on all 50 images. Results: docs/real-model.md.
#
#   bash docs/real-model.sh SAMPLE_DIR [OUT_DIR]            # about 70 minutes on 2 CPU cores
#   STAGE=final bash docs/real-model.sh ...                 # only the shipped model
#   STAGE=gap bash docs/real-model.sh ...                   # synthetic-only models on the real sample
#   STAGE=pretrain bash docs/real-model.sh ...              # 20 010 synthetic images, one pass
#   STAGE=pretrain-textured bash docs/real-model.sh ...     # the 10 000 textured ones only, lr 1e-4
#   STAGE=nested bash docs/real-model.sh ...                # the recipes on inner folds, per half
#   STAGE=estimate bash docs/real-model.sh ...              # the chosen recipe, on the held-out half
#   STAGE=ship bash docs/real-model.sh ...                  # the shipped model, with the nested estimate
#   STAGE=ensemble bash docs/real-model.sh ...              # test-time transforms, single-pass levers, scores
#   STAGE=ensemble-single bash docs/real-model.sh ...       # the single pass chosen per half, held out
#   STAGE=learned bash docs/real-model.sh ...               # the learned score against the others (5 folds)
#   STAGE=imagenet bash docs/real-model.sh ...              # ImageNet → synthetic → real, EfficientNet-Lite0
#   STAGE=anchor bash docs/real-model.sh ...                # a GG-CNN-style single-grasp network, same folds
#   STAGE=anchor-synthinit bash docs/real-model.sh ...      # the same, pretrained on synthetic scenes (RGB)
#   STAGE=anchor-tta bash docs/real-model.sh ...            # its nested models with test-time transforms
#   STAGE=anchor-turns bash docs/real-model.sh ...          # the same trained with every turn and the mirror
#   STAGE=anchor-rerank bash docs/real-model.sh ...         # the FCRN's hypotheses re-ranked by its quality
# (HALVES="0" or ONLY=name run a part; two at once with OMP_NUM_THREADS=1 use both cores.)
#
# Every recipe uses the demo model's CPU-sized network (ResNet-18 cut after 3 stages, 128 px input,
# 64 px maps) and the same epoch budget; "demo" as --init is the shipped synthetic-data model, i.e.
# pretraining on graspbag's synthetic set (docs/demo-model.md) as the stand-in for ImageNet weights.
set -euo pipefail
cd "$(dirname "$0")/.."
SAMPLE=${1:?usage: bash docs/real-model.sh SAMPLE_DIR [OUT_DIR], SAMPLE_DIR the real Cornell sample}
OUT=${2:-/tmp/graspbag-real}
STAGE=${STAGE:-all}
EPOCHS=${EPOCHS:-20}
mkdir -p "$OUT"

NET=(--backbone resnet18 --encoder-stages 3 --input-px 128 --dropout 0.1 --sigma-across 2.0)
OPT=(--epochs "$EPOCHS" --batch-size 8 --optimizer adam --weight-decay 1e-4 --precision "${CV_PRECISION:-bf16}" --device cpu --force)  # CV_PRECISION=fp32 on CPUs without bf16 convolutions
STRONG=(--flip --rotation 90 --brightness 0.25 --contrast 0.25 --saturation 0.3 --blur 0.3)

# name | M | extra options
RECIPES=(
  "scratch|5|--lr 1e-3"
  "synthinit|5|--lr 3e-4 --init demo"
  "synthinit-strong|5|--lr 3e-4 --init demo ${STRONG[*]}"
  "synthinit-strong-m1|1|--lr 3e-4 --init demo ${STRONG[*]}"
  # Added after the first two: their validation top-1 was highest after the first epochs and then
  # swung down, so a gentler fine-tune (a sixth of the rate, 8 epochs).
  "synthinit-gentle|5|--lr 5e-5 --init demo --epochs 8"
  "synthinit-gentle-m1|1|--lr 5e-5 --init demo --epochs 8"
  "synthinit-m1|1|--lr 3e-4 --init demo"
)
ONLY=${ONLY:-}  # a comma-separated subset of the recipe names

if [ "$STAGE" = all ] || [ "$STAGE" = cv ]; then
  for r in "${RECIPES[@]}"; do
    IFS='|' read -r name m extra <<<"$r"
    if [ -n "$ONLY" ] && [[ ",$ONLY," != *",$name,"* ]]; then continue; fi
    start=$(date +%s)
    models=()
    for fold in 0 1 2 3 4; do
      # shellcheck disable=SC2086
      graspbag train "$SAMPLE" -o "$OUT/$name-f$fold.pt" --split object --fold "$fold" -M "$m" \
        "${NET[@]}" "${OPT[@]}" $extra > "$OUT/$name-f$fold.log" 2>&1
      models+=(--model "$OUT/$name-f$fold.pt")
    done
    echo "$name: $(( $(date +%s) - start )) s of training" | tee "$OUT/$name.time"
    graspbag evaluate "$SAMPLE" "${models[@]}" --split object --fold all --device cpu \
      --json "$OUT/$name.json" --markdown "$OUT/$name.md" --force > "$OUT/$name.eval.txt"
    # The same predictions without the too-wide gate, for what the gate does to top-1.
    graspbag evaluate "$SAMPLE" "${models[@]}" --split object --fold all --device cpu \
      --max-opening-px 100000 --json "$OUT/$name-nogate.json" --force > "$OUT/$name-nogate.eval.txt"
  done
fi

if [ "$STAGE" = all ] || [ "$STAGE" = final ]; then
  FINAL=${FINAL:-synthinit}  # the best mean object-wise top-1 of the recipes (docs/real-model.md)
  for r in "${RECIPES[@]}"; do
    IFS='|' read -r name m extra <<<"$r"
    [ "$name" = "$FINAL" ] || continue
    start=$(date +%s)
    # --fold -1: every image trains, none is held out.
    # shellcheck disable=SC2086
    graspbag train "$SAMPLE" -o "$OUT/final.pt" --split object --fold -1 -M "$m" "${NET[@]}" "${OPT[@]}" $extra \
      > "$OUT/final.log" 2>&1
    echo "final ($name, all 50 images): $(( $(date +%s) - start )) s of training" | tee "$OUT/final.time"
  done
  # The shipped checkpoint: fp16, no training state, labelled (the single pass: 5-fold CV measured it).
  graspbag export "$OUT/final.pt" -o graspbag/model/shipped/cornell-sample.pt --half --force --tta 1 \
    --label "trained on 50 real Cornell images; tabletop objects on a plain background; not for driving a robot" \
    --measured "object-wise 5-fold CV on the 50-image Cornell sample: $(python3 docs/real_model_table.py "$OUT" --mean "$FINAL")"
fi

if [ "$STAGE" = gap ]; then
  # The domain gap: models trained on synthetic data only, evaluated on the real sample with no
  # fine-tuning, one per generator (the demo model's textured scenes, the Cornell-like ones) with the
  # same network, budget, seed and start. The start is the demo model (GAP_INIT=demo): a few more
  # epochs on each generator's data, so that the one difference is the data; from scratch
  # (GAP_INIT=none), a CPU session's budget of epochs leaves a model that finds no grasp at all.
  GAP_EPOCHS=${GAP_EPOCHS:-6}
  GAP_INIT=${GAP_INIT:-demo}
  PRECISION=${PRECISION:-fp32}  # bf16 where the CPU has bf16 convolutions (graspbag bench precision)
  if [ "$GAP_INIT" = none ]; then START=(--lr 1e-3); else START=(--init "$GAP_INIT" --lr 3e-4); fi
  for scene in ${SCENES:-textured cornell}; do
    data="$OUT/synth-$scene"
    if [ "$scene" = textured ]; then
      graspbag synth "$data" --objects-per-class 5 --views 6 --seed 1 --force > /dev/null  # the demo's 240
    else
      graspbag synth "$data" --scene cornell --objects-per-class 3 --views 6 --seed 1 --force > /dev/null  # 234
    fi
    name="gap-$scene-$GAP_INIT-e$GAP_EPOCHS"
    start=$(date +%s)
    graspbag train "$data" -o "$OUT/$name.pt" --split image --fold -1 -M 5 "${NET[@]}" "${START[@]}" \
      --epochs "$GAP_EPOCHS" --batch-size 8 --optimizer adam --weight-decay 1e-4 \
      --precision "$PRECISION" --device cpu --force > "$OUT/$name.log" 2>&1
    echo "$name: $(( $(date +%s) - start )) s of training" | tee "$OUT/$name.time"
    graspbag evaluate "$SAMPLE" --model "$OUT/$name.pt" --whole --device cpu \
      --json "$OUT/$name.json" --force | tee "$OUT/$name.eval.txt"
    for n in 2 4; do  # test-time augmentation: each head's maps averaged over N flips and turns, or pooled
      graspbag evaluate "$SAMPLE" --model "$OUT/$name.pt" --whole --device cpu --tta "$n" --tta-average \
        --json "$OUT/$name-tta$n.json" --force | tee "$OUT/$name-tta$n.eval.txt"
      graspbag evaluate "$SAMPLE" --model "$OUT/$name.pt" --whole --device cpu --tta "$n" --tta-pool \
        --json "$OUT/$name-pool$n.json" --force | tee "$OUT/$name-pool$n.eval.txt"
    done
  done
  for n in 1 2 4 8; do  # the demo model itself, with and without test-time augmentation
    graspbag evaluate "$SAMPLE" --model demo --whole --device cpu --tta "$n" --tta-average --force | grep '^| mean'
    graspbag evaluate "$SAMPLE" --model demo --whole --device cpu --tta "$n" --tta-pool --force | grep '^| mean'
  done
fi

# Pretraining at scale, co-training, and recipes chosen without leakage (nested CV).
BIG=${BIG:-$OUT/big}  # the large synthetic sets (20 010 images, 8.8 GB)
PRECISION=${PRECISION:-fp32}  # bf16 where the CPU has bf16 convolutions (graspbag bench precision)
if [ "$STAGE" = pretrain ]; then
  # 10 000 textured scenes (the demo's generator, other seeds) and 10 010 Cornell-like ones; then one
  # pass over both from the demo model: half of every batch from each, each image once.
  [ -d "$BIG/synth-textured" ] || graspbag synth "$BIG/synth-textured" --objects-per-class 125 --views 10 --seed 11
  [ -d "$BIG/synth-cornell" ] || graspbag synth "$BIG/synth-cornell" --scene cornell --objects-per-class 77 --views 10 --seed 12
  start=$(date +%s)
  graspbag train "$BIG/synth-textured" -o "$OUT/big.pt" --split image --fold -1 -M 5 "${NET[@]}" \
    --init demo --lr 3e-4 --epochs 1 --copies 1 --batch-size 8 --optimizer adam --weight-decay 1e-4 \
    --mix "$BIG/synth-cornell" --mix-share 0.5 --precision "$PRECISION" --device cpu --force > "$OUT/big.log" 2>&1
  echo "big: $(( $(date +%s) - start )) s of training" | tee "$OUT/big.time"
  # The domain gap after pretraining at scale: synthetic only, on every real image.
  graspbag evaluate "$SAMPLE" --model "$OUT/big.pt" --whole --device cpu --json "$OUT/big-whole.json" --force \
    | tee "$OUT/big-whole.txt"
  for n in 2 4; do  # test-time augmentation, averaged and pooled
    graspbag evaluate "$SAMPLE" --model "$OUT/big.pt" --whole --device cpu --tta "$n" --tta-average --force | grep '^| mean'
    graspbag evaluate "$SAMPLE" --model "$OUT/big.pt" --whole --device cpu --tta "$n" --tta-pool --force | grep '^| mean'
  done
fi
if [ "$STAGE" = pretrain-textured ]; then
  # The pass that separates why the first one hurt: the 10 000 textured scenes only, a third of the rate.
  start=$(date +%s)
  graspbag train "$BIG/synth-textured" -o "$OUT/big-textured.pt" --split image --fold -1 -M 5 "${NET[@]}" \
    --init demo --lr 1e-4 --epochs 1 --copies 1 --batch-size 8 --optimizer adam --weight-decay 1e-4 \
    --precision "$PRECISION" --device cpu --force > "$OUT/big-textured.log" 2>&1
  echo "big-textured: $(( $(date +%s) - start )) s of training" | tee "$OUT/big-textured.time"
  graspbag evaluate "$SAMPLE" --model "$OUT/big-textured.pt" --whole --device cpu --force | grep '^| mean'
  for n in 2 4; do
    graspbag evaluate "$SAMPLE" --model "$OUT/big-textured.pt" --whole --device cpu --tta "$n" --tta-pool --force \
      | grep '^| mean'
  done
fi

# name | options besides the shared network and budget; "big" is the pretrain stage's model;
# "model:M": no training on real images, M used as it is (synthetic data only)
N_EPOCHS=${N_EPOCHS:-10}
NESTED=(
  "demo-only|model:demo"
  "big-only|model:$OUT/big.pt"
  "synthinit|--init demo --lr 3e-4"
  "cotrain|--init demo --lr 3e-4 --mix $BIG/synth-cornell --mix-share 0.5"
  "bigsynth|--init $OUT/big.pt --lr 3e-4"
  "bigsynth-cotrain|--init $OUT/big.pt --lr 3e-4 --mix $BIG/synth-cornell --mix-share 0.5"
  # STAGE=imagenet's pretrained EfficientNet-Lite0 (ImageNet, then synthetic), in place of the ResNet-18
  "lite0-chain|--backbone efficientnet_lite0 --init $OUT/lite0-synth.pt --lr 3e-4"
  # the same at a 192 and a 256 px input (96 and 128 px maps), added after the shipped model was chosen:
  # not among the selection's candidates (docs/real_model_table.py), measured beside it (STAGE=nested
  # ONLY=lite0-chain-192, then STAGE=estimate RECIPE=lite0-chain-192; the same for 256)
  "lite0-chain-192|--backbone efficientnet_lite0 --init $OUT/lite0-synth.pt --lr 3e-4 --input-px 192"
  "lite0-chain-256|--backbone efficientnet_lite0 --init $OUT/lite0-synth.pt --lr 3e-4 --input-px 256"
  # the shipped recipe with its copies turned over the whole circle and mirrored, so that every
  # test-time view is a pose it was trained on (STAGE=estimate RECIPE=lite0-chain-256-circle)
  "lite0-chain-256-circle|--backbone efficientnet_lite0 --init $OUT/lite0-synth.pt --lr 3e-4 --input-px 256 --rotation 180 --flip"
)
N_OPT=(--epochs "$N_EPOCHS" --batch-size 8 --optimizer adam --weight-decay 1e-4 --precision "$PRECISION" --device cpu --force)
if [ "$STAGE" = nested ]; then
  # Nested object-wise cross-validation: the sample's 14 objects in two halves; with one half held
  # out, every recipe is compared on three object-wise inner folds of the other; the best of them
  # (inner mean top-1) is trained on all of the other half and measured once on the held-out half.
  for half in ${HALVES:-0 1}; do
    for r in "${NESTED[@]}"; do
      IFS='|' read -r name extra <<<"$r"
      if [ -n "$ONLY" ] && [[ ",$ONLY," != *",$name,"* ]]; then continue; fi
      if [[ "$extra" == model:* ]]; then  # trained on none of the sample: the same model for every fold
        for tta in "" "+pool4" "+pool8"; do
          flags=(); [ -n "$tta" ] && flags=(--tta "${tta#+pool}" --tta-pool)
          graspbag evaluate "$SAMPLE" --model "${extra#model:}" --every-fold --split object --holdout "$half" \
            --fold all --device cpu "${flags[@]}" --json "$OUT/n$half-$name$tta.json" --force > "$OUT/n$half-$name$tta.eval.txt"
        done
        continue
      fi
      start=$(date +%s)
      models=()
      for fold in 0 1 2; do
        # shellcheck disable=SC2086
        graspbag train "$SAMPLE" -o "$OUT/n$half-$name-f$fold.pt" --split object --holdout "$half" --fold "$fold" \
          -M 5 "${NET[@]}" "${N_OPT[@]}" $extra > "$OUT/n$half-$name-f$fold.log" 2>&1
        models+=(--model "$OUT/n$half-$name-f$fold.pt")
      done
      echo "n$half-$name: $(( $(date +%s) - start )) s of training" | tee "$OUT/n$half-$name.time"
      graspbag evaluate "$SAMPLE" "${models[@]}" --split object --holdout "$half" --fold all --device cpu \
        --json "$OUT/n$half-$name.json" --force > "$OUT/n$half-$name.eval.txt"
      # The same models with pooled test-time augmentation (4 and 8 transforms): inference options chosen
      # like a recipe.
      for n in 4 8; do
        graspbag evaluate "$SAMPLE" "${models[@]}" --split object --holdout "$half" --fold all --device cpu \
          --tta "$n" --tta-pool --json "$OUT/n$half-$name+pool$n.json" --force > "$OUT/n$half-$name+pool$n.eval.txt"
      done
    done
  done
fi
if [ "$STAGE" = estimate ]; then
  # RECIPE=name: that recipe measured on the held-out halves beside the selection (its own files,
  # n$half-selected-name.pt, n$half-estimate-name-*.json), for a recipe added after the shipped model
  # was chosen; without it, the recipe the inner folds chose (docs/real_model_table.py --select).
  tag=${RECIPE:+-$RECIPE}
  for half in ${HALVES:-0 1}; do
    chosen=${RECIPE:-$(python3 docs/real_model_table.py "$OUT" --select "$half")}  # recipe[+poolN]
    for r in "${NESTED[@]}"; do
      IFS='|' read -r name extra <<<"$r"
      [ "$name" = "${chosen%+pool*}" ] || continue
      if [[ "$extra" == model:* ]]; then
        graspbag export "${extra#model:}" -o "$OUT/n$half-selected$tag.pt" --force > /dev/null  # as it is
        for tta in plain pool4 pool8; do
          flags=(); [ "$tta" != plain ] && flags=(--tta "${tta#pool}" --tta-pool)
          graspbag evaluate "$SAMPLE" --model "$OUT/n$half-selected$tag.pt" --every-fold --split object --holdout "$half" \
            --fold estimate --device cpu "${flags[@]}" --json "$OUT/n$half-estimate$tag-$tta.json" --force \
            | tee "$OUT/n$half-estimate$tag-$tta.eval.txt"
        done
        continue
      fi
      start=$(date +%s)
      # shellcheck disable=SC2086
      graspbag train "$SAMPLE" -o "$OUT/n$half-selected$tag.pt" --split object --holdout "$half" --fold -1 \
        -M 5 "${NET[@]}" "${N_OPT[@]}" $extra > "$OUT/n$half-selected$tag.log" 2>&1
      echo "n$half-selected ($chosen): $(( $(date +%s) - start )) s of training" | tee "$OUT/n$half-selected$tag.time"
      # Its own fold is the held-out half: measured once with the chosen inference (the estimate),
      # and, for the record only, with the other.
      graspbag evaluate "$SAMPLE" --model "$OUT/n$half-selected$tag.pt" --device cpu \
        --json "$OUT/n$half-estimate$tag-plain.json" --force | tee "$OUT/n$half-estimate$tag-plain.eval.txt"
      # and a frame with no grasp fitted again about each map's peak (cornell-sample's default since
      # 2026-12-24; it changes nothing where some hypothesis is valid, as at x4 and x8 here)
      graspbag evaluate "$SAMPLE" --model "$OUT/n$half-selected$tag.pt" --device cpu --refit-no-grasp \
        --json "$OUT/n$half-estimate$tag-plain-refit.json" --force | tee "$OUT/n$half-estimate$tag-plain-refit.eval.txt"
      for n in 4 8; do
        graspbag evaluate "$SAMPLE" --model "$OUT/n$half-selected$tag.pt" --device cpu --tta "$n" --tta-pool \
          --json "$OUT/n$half-estimate$tag-pool$n.json" --force | tee "$OUT/n$half-estimate$tag-pool$n.eval.txt"
        graspbag evaluate "$SAMPLE" --model "$OUT/n$half-selected$tag.pt" --device cpu --tta "$n" --tta-pool \
          --refit-no-grasp --json "$OUT/n$half-estimate$tag-pool$n-refit.json" --force \
          | tee "$OUT/n$half-estimate$tag-pool$n-refit.eval.txt"
      done
    done
  done
fi

if [ "$STAGE" = ship ]; then
  # The shipped cornell-sample (replacing STAGE=final's): the recipe and inference with the best mean
  # over both halves' inner folds, trained on all 50 images; graspbag models carries the nested estimate.
  # RECIPE=name TTA=N: a recipe measured beside the selection (STAGE=estimate RECIPE=name), shipped with
  # N transforms and its held-out figures (how today's cornell-sample was made: RECIPE=lite0-chain-256 TTA=1).
  # NAME=cornell-sample-x4: ship it under another name, beside cornell-sample (how cornell-sample-x4 was
  # made, 2026-12-24: NAME=cornell-sample-x4 RECIPE=lite0-chain-256-circle TTA=4 REFIT=1)
  chosen=${RECIPE:+$RECIPE+pool${TTA:-1}}
  chosen=${chosen:-$(python3 docs/real_model_table.py "$OUT" --select all)}
  final="$OUT/final${RECIPE:+-$RECIPE}.pt"  # a recipe's model on all 50 images is trained once
  for r in "${NESTED[@]}"; do
    IFS='|' read -r name extra <<<"$r"
    [ "$name" = "${chosen%+pool*}" ] || continue
    if [[ "$extra" == model:* ]]; then graspbag export "${extra#model:}" -o "$final" --force; continue; fi
    [ -n "${RECIPE:-}" ] && [ -f "$final" ] && continue
    start=$(date +%s)
    # shellcheck disable=SC2086
    graspbag train "$SAMPLE" -o "$final" --split object --fold -1 -M 5 "${NET[@]}" "${N_OPT[@]}" $extra \
      > "${final%.pt}.log" 2>&1
    echo "final ($chosen, all 50 images): $(( $(date +%s) - start )) s of training" | tee "${final%.pt}.time"
  done
  inference=(--tta 1); [[ "$chosen" == *+pool* ]] && inference=(--tta "${chosen##*+pool}")  # as it was chosen
  if [ -n "${RECIPE:-}" ]; then
    measured=$(python3 docs/real_model_table.py "$OUT" --measured-beside "$RECIPE" "${TTA:-1}" ${REFIT:+--refit})
  else
    measured=$(python3 docs/real_model_table.py "$OUT" --measured)
  fi
  # REFIT=1: the inference refits a frame with no grasp about each map's peak (how today's cornell-sample
  # was re-exported, 2026-12-24, its measured line written from the -plain-refit figures of STAGE=estimate)
  if [ -n "${REFIT:-}" ]; then inference+=(--refit-no-grasp); fi
  ship=${NAME:-cornell-sample}
  label=$(python3 -c "from graspbag.model.shipped import SHIPPED; print(SHIPPED['$ship'].label)")
  graspbag export "$final" -o "graspbag/model/shipped/$ship.pt" --half --force "${inference[@]}" \
    --label "$label" --measured "$measured"
  # its int8 network beside it, calibrated on its own training images (docs/int8.md)
  graspbag export "$ship" --int8 --beside --calibrate "$SAMPLE" --calibration-images 50 --force
  graspbag evaluate "$SAMPLE" --model "$ship" --whole --device cpu --force | tee "$OUT/final-$ship-whole.txt"
  graspbag evaluate "$SAMPLE" --model "$ship" --whole --device cpu --tta 1 --force | grep '^| mean'
fi

# The ensemble in the run path and its levers: each recipe fine-tuned on the three inner folds of each half
# (as STAGE=nested), then measured on the inner folds at 1, 4 and 8 pooled test-time transforms with
# top-1 under every ranking score (template, nll, peak, consensus) in each JSON; "circle" turns the
# training copies over the whole circle and mirrors half of them (the single pass covering orientations
# itself); "m10" has the paper's ten heads (the five new ones start fresh); "192" a 192 px input (96 px
# maps) from the same encoder; "distill" the ensemble as teacher: the same fine-tune on a copy of the
# sample whose positives also hold the demo model's top 3 hypotheses pooled over 8 transforms
# (docs/distill.py; the demo model saw none of the sample). The demo model (no real image) is measured
# on all 50 images the same way.
ENSEMBLE=(
  "synthinit|--init demo --lr 3e-4"
  "synthinit-circle|--init demo --lr 3e-4 --rotation 180 --flip"
  "synthinit-m10|--init demo --lr 3e-4 -M 10"
  "synthinit-192|--init demo --lr 3e-4 --input-px 192"
  "distill|--init demo --lr 3e-4"
)
if [ "$STAGE" = ensemble ]; then
  for n in 1 2 4 8; do
    [ -f "$OUT/e-demo-x$n.json" ] || graspbag evaluate "$SAMPLE" --model demo --whole --device cpu --tta "$n" \
      --json "$OUT/e-demo-x$n.json" --force > "$OUT/e-demo-x$n.txt"
  done
  for half in ${HALVES:-0 1}; do
    for r in "${ENSEMBLE[@]}"; do
      IFS='|' read -r name extra <<<"$r"
      if [ -n "$ONLY" ] && [[ ",$ONLY," != *",$name,"* ]]; then continue; fi
      models=()
      data="$SAMPLE"
      if [ "$name" = distill ]; then
        data="$OUT/distill-data"
        [ -d "$data" ] || python3 docs/distill.py "$SAMPLE" "$data" --teacher demo --tta 8 --top 3
      fi
      for fold in 0 1 2; do
        [ -f "$OUT/e$half-$name-f$fold.pt" ] || \
          graspbag train "$data" -o "$OUT/e$half-$name-f$fold.pt" --split object --holdout "$half" --fold "$fold" \
            -M 5 "${NET[@]}" "${N_OPT[@]}" $extra > "$OUT/e$half-$name-f$fold.log" 2>&1
        models+=(--model "$OUT/e$half-$name-f$fold.pt")
      done
      for n in 1 4 8; do
        [ -f "$OUT/e$half-$name-x$n.json" ] || graspbag evaluate "$SAMPLE" "${models[@]}" --split object \
          --holdout "$half" --fold all --device cpu --tta "$n" --json "$OUT/e$half-$name-x$n.json" --force \
          > "$OUT/e$half-$name-x$n.txt"
      done
    done
  done
  # The held-out halves with the nested selection's choices (half 0: synthinit trained on the other
  # half; half 1: the demo model as it is), at each number of transforms: the estimate of each inference.
  for half in ${HALVES:-0 1}; do
    if [ "$half" = 0 ]; then
      [ -f "$OUT/e0-selected.pt" ] || graspbag train "$SAMPLE" -o "$OUT/e0-selected.pt" --split object --holdout 0 \
        --fold -1 -M 5 "${NET[@]}" "${N_OPT[@]}" --init demo --lr 3e-4 > "$OUT/e0-selected.log" 2>&1
      chosen=(--model "$OUT/e0-selected.pt")
    else
      chosen=(--model demo --every-fold --split object --holdout 1)
    fi
    for n in 1 4 8; do
      [ -f "$OUT/e$half-estimate-x$n.json" ] || graspbag evaluate "$SAMPLE" "${chosen[@]}" --fold estimate \
        --device cpu --tta "$n" --json "$OUT/e$half-estimate-x$n.json" --force > "$OUT/e$half-estimate-x$n.txt"
    done
  done
  python3 docs/real_model_table.py "$OUT" --ensemble
fi

if [ "$STAGE" = ensemble-single ]; then
  # The single pass chosen like a recipe: each half's best inner-fold top-1 at x1 among the fine-tunes
  # of STAGE=ensemble (half 0: synthinit-192, 70.4 %; half 1: synthinit, 62.5 %, tied with m10), trained
  # on all of the other half and measured once on the held-out half (x1, and x2 / x4 for the record).
  for half in ${HALVES:-0 1}; do
    if [ "$half" = 0 ]; then pick="--input-px 192"; else pick=""; fi
    # shellcheck disable=SC2086
    [ -f "$OUT/s$half-selected.pt" ] || graspbag train "$SAMPLE" -o "$OUT/s$half-selected.pt" --split object \
      --holdout "$half" --fold -1 -M 5 "${NET[@]}" "${N_OPT[@]}" --init demo --lr 3e-4 $pick > "$OUT/s$half-selected.log" 2>&1
    for n in 1 2 4; do
      [ -f "$OUT/s$half-estimate-x$n.json" ] || graspbag evaluate "$SAMPLE" --model "$OUT/s$half-selected.pt" \
        --fold estimate --device cpu --tta "$n" --json "$OUT/s$half-estimate-x$n.json" --force > "$OUT/s$half-estimate-x$n.txt"
    done
  done
  python3 docs/real_model_table.py "$OUT" --ensemble
fi

if [ "$STAGE" = all ] || [ "$STAGE" = baseline ]; then
  # The demo model alone (synthetic data only, never fine-tuned) on every image of the sample.
  graspbag evaluate "$SAMPLE" --model demo --whole --device cpu --json "$OUT/demo-whole.json" --force > "$OUT/demo-whole.txt"
fi

if [ "$STAGE" = learned ]; then
  # The learned score (graspbag.core.learned) against template, NLL, peak and consensus on the sample's
  # five object-wise folds: each fold's model is the shipped recipe (synthinit, 10 epochs) trained
  # without the fold's objects; its learned ranking is learned on synthetic scenes of both kinds only
  # (new seeds: neither the demo's training set nor anything of the sample), with the inference it is
  # measured with (4 or 8 test-time transforms ranked together); evaluate then gives top-1 under every
  # score on the held-out fold. About 25 minutes on the AMD EPYC's two cores.
  graspbag synth "$OUT/learn-textured" --scene textured --seed 11 --objects-per-class 6 --views 6 --force > /dev/null
  graspbag synth "$OUT/learn-cornell" --scene cornell --seed 12 --objects-per-class 4 --views 6 --force > /dev/null
  for fold in 0 1 2 3 4; do
    [ -f "$OUT/learned-f$fold.pt" ] || graspbag train "$SAMPLE" -o "$OUT/learned-f$fold.pt" --split object \
      --fold "$fold" -M 5 "${NET[@]}" --epochs 10 --batch-size 8 --optimizer adam --weight-decay 1e-4 \
      --precision "${PRECISION:-fp32}" --device cpu --force --init demo --lr 3e-4 > "$OUT/learned-f$fold.log" 2>&1
  done
  for n in 4 8; do
    models=()
    for fold in 0 1 2 3 4; do
      graspbag export "$OUT/learned-f$fold.pt" -o "$OUT/learned-f$fold-x$n.pt" --tta "$n" --force \
        --learn-ranking "$OUT/learn-textured" --learn-ranking "$OUT/learn-cornell" --learn-images 300
      models+=(--model "$OUT/learned-f$fold-x$n.pt")
    done
    graspbag evaluate "$SAMPLE" "${models[@]}" --split object --fold all --device cpu \
      --json "$OUT/learned-x$n.json" --force | tee "$OUT/learned-x$n.txt"
  done
fi

if [ "$STAGE" = imagenet ]; then
  # ImageNet → synthetic → real (docs/real-model.md "ImageNet encoders"): an EfficientNet-Lite0 encoder
  # with the wheel's ImageNet weights and the demo model's decoder and heads, pretrained on synthetic
  # scenes of both kinds as the demo model was made (its 240 textured scenes, seed 1, and 240
  # Cornell-like ones, seed 2, half of every batch each; shape-wise fold 0 held out for validation), then
  # fine-tuned on the real sample with the shipped recipe (10 epochs); beside it the shipped recipe
  # itself and the ImageNet encoder fine-tuned with no synthetic step. The sample's five object-wise folds
  # (as STAGE=learned), every recipe fixed in advance; top-1 under every score at 1, 4 and 8 transforms.
  # About 45 minutes on the AMD EPYC's two cores (RECIPE_ONLY=name runs one; two at once with
  # OMP_NUM_THREADS=1 use both cores).
  LITE=(--backbone efficientnet_lite0 --encoder-stages 3 --input-px 128 --dropout 0.1 --sigma-across 2.0)
  FT=(--epochs 10 --batch-size 8 --optimizer adam --weight-decay 1e-4 --precision "$PRECISION" --device cpu --force)
  [ -d "$OUT/syn-textured" ] || graspbag synth "$OUT/syn-textured" --scene textured --objects-per-class 5 --views 6 --seed 1 > /dev/null
  [ -d "$OUT/syn-cornell" ] || graspbag synth "$OUT/syn-cornell" --scene cornell --objects-per-class 5 --views 6 --seed 2 > /dev/null
  if [ ! -f "$OUT/lite0-synth.pt" ]; then
    start=$(date +%s)
    graspbag train "$OUT/syn-textured" -o "$OUT/lite0-synth.pt" --mix "$OUT/syn-cornell" --mix-share 0.5 -M 5 \
      --split shape --fold 0 "${LITE[@]}" --epochs 10 --batch-size 8 --optimizer adam --lr 3e-4 \
      --weight-decay 1e-4 --precision "$PRECISION" --device cpu --force --backbone-weights imagenet --init demo \
      > "$OUT/lite0-synth.log" 2>&1
    echo "lite0-synth: $(( $(date +%s) - start )) s of training" | tee "$OUT/lite0-synth.time"
  fi
  IMAGENET_RECIPES=(
    "synthinit|${NET[*]} --init demo --lr 3e-4"
    "lite0-chain|${LITE[*]} --init $OUT/lite0-synth.pt --lr 3e-4"
    "lite0-imagenet|${LITE[*]} --backbone-weights imagenet --init demo --lr 3e-4"
    # added after the nested halves measured it (STAGE=estimate RECIPE=lite0-chain-256): the chain at 256 px
    "lite0-chain-256|${LITE[*]} --init $OUT/lite0-synth.pt --lr 3e-4 --input-px 256"
    # and with every turn and the mirror in its training copies (STAGE=estimate RECIPE=lite0-chain-256-circle)
    "lite0-chain-256-circle|${LITE[*]} --init $OUT/lite0-synth.pt --lr 3e-4 --input-px 256 --rotation 180 --flip"
  )
  for r in "${IMAGENET_RECIPES[@]}"; do
    IFS='|' read -r name extra <<<"$r"
    if [ -n "${RECIPE_ONLY:-}" ] && [ "$name" != "$RECIPE_ONLY" ]; then continue; fi
    start=$(date +%s)
    models=()
    for fold in 0 1 2 3 4; do
      # shellcheck disable=SC2086
      [ -f "$OUT/in-$name-f$fold.pt" ] || graspbag train "$SAMPLE" -o "$OUT/in-$name-f$fold.pt" --split object \
        --fold "$fold" -M 5 "${FT[@]}" $extra > "$OUT/in-$name-f$fold.log" 2>&1
      models+=(--model "$OUT/in-$name-f$fold.pt")
    done
    echo "in-$name: $(( $(date +%s) - start )) s of training" | tee "$OUT/in-$name.time"
    for n in 1 4 8; do
      graspbag evaluate "$SAMPLE" "${models[@]}" --split object --fold all --device cpu --tta "$n" \
        --json "$OUT/in-$name-x$n.json" --force > "$OUT/in-$name-x$n.txt"
      graspbag evaluate "$SAMPLE" "${models[@]}" --split object --fold all --device cpu --tta "$n" \
        --refit-no-grasp --json "$OUT/in-$name-x$n-refit.json" --force > "$OUT/in-$name-x$n-refit.txt"
    done
  done
fi

if [ "$STAGE" = anchor ] || [ "$STAGE" = anchor-synthinit ]; then
  # The anchor with the FCRN's synthinit recipe: pretrained on graspbag's synthetic Cornell-like scenes
  # (RGB: the synthetic scenes have no depth), 10 epochs, then fine-tuned per fold at 3e-4.
  [ -d "$OUT/syn-cornell" ] || graspbag synth "$OUT/syn-cornell" --scene cornell --objects-per-class 5 --views 6 --seed 2 > /dev/null
  [ -f "$OUT/ggcnn-synth.onnx" ] || graspbag train-ggcnn "$OUT/syn-cornell" -o "$OUT/ggcnn-synth.onnx" --split image \
    --fold -1 --epochs 10 --batch-size 8 --input-px 128 --crop-px 350 --force > "$OUT/ggcnn-synth.log" 2>&1
  models=()
  for fold in 0 1 2 3 4; do
    graspbag train-ggcnn "$SAMPLE" -o "$OUT/ggcnn-synthinit-f$fold.onnx" --init "$OUT/ggcnn-synth.onnx" --lr 3e-4 \
      --split object --fold "$fold" --epochs "$EPOCHS" --batch-size 8 --input-px 128 --crop-px 350 --force \
      > "$OUT/ggcnn-synthinit-f$fold.log" 2>&1
    models+=(--model "$OUT/ggcnn-synthinit-f$fold.onnx")
  done
  graspbag evaluate "$SAMPLE" "${models[@]}" --split object --fold all --device cpu \
    --json "$OUT/ggcnn-synthinit.json" --markdown "$OUT/ggcnn-synthinit.md" --force > "$OUT/ggcnn-synthinit.txt"
  graspbag evaluate "$SAMPLE" --model "$OUT/ggcnn-synth.onnx" --split object --fold 0 --whole --device cpu \
    --json "$OUT/ggcnn-synth-only.json" --force > "$OUT/ggcnn-synth-only.txt"
  for h in 0 1; do
    graspbag train-ggcnn "$SAMPLE" -o "$OUT/ggcnn-synthinit-h$h.onnx" --init "$OUT/ggcnn-synth.onnx" --lr 3e-4 \
      --split object --fold -1 --holdout "$h" --epochs "$EPOCHS" --batch-size 8 --input-px 128 --crop-px 350 \
      --force > "$OUT/ggcnn-synthinit-h$h.log" 2>&1
    graspbag evaluate "$SAMPLE" --model "$OUT/ggcnn-synthinit-h$h.onnx" --split object --holdout "$h" \
      --fold estimate --device cpu --json "$OUT/ggcnn-synthinit-h$h.json" --force > "$OUT/ggcnn-synthinit-h$h.txt"
  done
fi

anchor_views() {
  # The nested estimate of the anchors $OUT/$1-h0.onnx and -h1.onnx at each number of test-time views
  # given after it: each image's views' four maps mapped back, the angle pairs turned with them,
  # averaged, then the peaks.
  local prefix=$1
  shift
  for h in 0 1; do
    for n in "$@"; do
      graspbag evaluate "$SAMPLE" --model "$OUT/$prefix-h$h.onnx" --split object --holdout "$h" \
        --fold estimate --device cpu --tta "$n" --json "$OUT/$prefix-h$h-x$n.json" --force \
        > "$OUT/$prefix-h$h-x$n.txt"
    done
  done
}

if [ "$STAGE" = anchor-tta ]; then
  # The pretrained anchor's nested models (STAGE=anchor-synthinit first) with test-time transforms.
  anchor_views ggcnn-synthinit 2 4 8
fi

if [ "$STAGE" = anchor-turns ]; then
  # The pretrained anchor again, every stage augmented with every turn and the mirror (--rotation 180
  # --flip: each test-time view is a crop it has seen), then its nested estimate at 1, 2, 4 and 8 views.
  TURNS=(--rotation 180 --flip)
  [ -d "$OUT/syn-cornell" ] || graspbag synth "$OUT/syn-cornell" --scene cornell --objects-per-class 5 --views 6 --seed 2 > /dev/null
  [ -f "$OUT/ggcnn-turns-synth.onnx" ] || graspbag train-ggcnn "$OUT/syn-cornell" -o "$OUT/ggcnn-turns-synth.onnx" \
    --split image --fold -1 --epochs 10 --batch-size 8 --input-px 128 --crop-px 350 "${TURNS[@]}" --force \
    > "$OUT/ggcnn-turns-synth.log" 2>&1
  for h in 0 1; do
    graspbag train-ggcnn "$SAMPLE" -o "$OUT/ggcnn-turns-h$h.onnx" --init "$OUT/ggcnn-turns-synth.onnx" --lr 3e-4 \
      --split object --fold -1 --holdout "$h" --epochs "$EPOCHS" --batch-size 8 --input-px 128 --crop-px 350 \
      "${TURNS[@]}" --force > "$OUT/ggcnn-turns-h$h.log" 2>&1
  done
  anchor_views ggcnn-turns 1 2 4 8
fi

if [ "$STAGE" = anchor-rerank ]; then
  # The FCRN's pooled hypotheses re-ranked by the anchor's quality, nested (docs/anchor_rerank.py): needs
  # STAGE=nested's inner-fold and selected models (n$h-synthinit-f$k.pt, n$h-selected.pt) and
  # STAGE=anchor-synthinit's; trains the anchor on each inner fold as that stage trains it on a half.
  for h in 0 1; do
    for k in 0 1 2; do
      [ -f "$OUT/anchor-h$h-f$k.onnx" ] || graspbag train-ggcnn "$SAMPLE" -o "$OUT/anchor-h$h-f$k.onnx" \
        --init "$OUT/ggcnn-synth.onnx" --lr 3e-4 --split object --fold "$k" --holdout "$h" --epochs "$EPOCHS" \
        --batch-size 8 --input-px 128 --crop-px 350 --force > "$OUT/anchor-h$h-f$k.log" 2>&1
    done
  done
  for n in 4 8; do
    python3 docs/anchor_rerank.py "$SAMPLE" "$OUT" "$n" | tee "$OUT/anchor-rerank-x$n.txt"
  done
fi

if [ "$STAGE" = anchor ]; then
  # The paper's comparison against a single-grasp regressor: a GG-CNN-style network (graspbag train-ggcnn,
  # a random initialisation, as the FCRN's "scratch" recipe) on the same object-wise folds with the same
  # epochs, batch size, input and crop as the FCRN recipes, seeing RGB, depth or RGB-D; then the nested
  # estimate of each (trained on all objects outside a held-out half, measured on that half).
  for input in ${ANCHOR_INPUTS:-rgb depth rgbd}; do
    start=$(date +%s)
    models=()
    for fold in 0 1 2 3 4; do
      graspbag train-ggcnn "$SAMPLE" -o "$OUT/ggcnn-$input-f$fold.onnx" --input "$input" --split object \
        --fold "$fold" --epochs "$EPOCHS" --batch-size 8 --input-px 128 --crop-px 350 --force \
        > "$OUT/ggcnn-$input-f$fold.log" 2>&1
      models+=(--model "$OUT/ggcnn-$input-f$fold.onnx")
    done
    echo "ggcnn-$input: $(( $(date +%s) - start )) s of training" | tee "$OUT/ggcnn-$input.time"
    graspbag evaluate "$SAMPLE" "${models[@]}" --split object --fold all --device cpu \
      --json "$OUT/ggcnn-$input.json" --markdown "$OUT/ggcnn-$input.md" --force > "$OUT/ggcnn-$input.txt"
    for h in 0 1; do
      graspbag train-ggcnn "$SAMPLE" -o "$OUT/ggcnn-$input-h$h.onnx" --input "$input" --split object --fold -1 \
        --holdout "$h" --epochs "$EPOCHS" --batch-size 8 --input-px 128 --crop-px 350 --force \
        > "$OUT/ggcnn-$input-h$h.log" 2>&1
      graspbag evaluate "$SAMPLE" --model "$OUT/ggcnn-$input-h$h.onnx" --split object --holdout "$h" \
        --fold estimate --device cpu --json "$OUT/ggcnn-$input-h$h.json" --force > "$OUT/ggcnn-$input-h$h.txt"
    done
  done
fi
