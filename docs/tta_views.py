"""Each test-time view alone, on held-out images: how often it finds no valid hypothesis, and how often
its own top-1 is right (the rectangle metric), per view of :data:`TTA_TRANSFORMS`.

python3 docs/tta_views.py SAMPLE_DIR MODEL [MODEL ...]

A model with a held-out half (``graspbag train --holdout H --fold -1``, ``docs/real-model.sh``'s
``n$H-selected-*.pt``) is measured on that half's images only; any other model on every image (its own
training images, then: a check, not an estimate). Shows whether a view asks the model about a pose its
training copies never had (``--rotation`` turns them by at most 60 degrees unless told otherwise,
``--flip`` mirrors them).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from graspbag.core.metric import is_correct
from graspbag.core.ranking import RankingConfig
from graspbag.datasets.cornell import read_cornell
from graspbag.datasets.splits import SplitKind
from graspbag.model.checkpoint import load_model
from graspbag.model.config import ESTIMATE, Precision
from graspbag.model.inference import TTA_TRANSFORMS, Predictor, tta_views, view_pixels
from graspbag.model.shipped import resolve_model
from graspbag.model.training import split_samples


def measure(sample: Path, model: str) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    ckpt = load_model(resolve_model(model))
    pre, samples = ckpt.preprocess(), list(read_cornell(sample).samples)
    holdout = ckpt.provenance.get("holdout")
    if holdout is not None:
        seed = int(ckpt.provenance.get("train_config", {}).get("split_seed", 0))
        samples = split_samples(samples, SplitKind.OBJECT, ESTIMATE, seed, int(holdout)).test
    predictor = Predictor(
        ckpt.build().eval(), torch.device("cpu"), Precision.FP32, ckpt.ranking(RankingConfig())
    )
    n = len(TTA_TRANSFORMS)
    none, invalid, right = np.zeros(n), np.zeros(n), np.zeros(n)
    for s in samples:
        image = s.read_image()
        views = tta_views(pre, image.shape[1], image.shape[0], n)
        result = predictor.rank(predictor.maps(torch.from_numpy(view_pixels(image, views, pre.input_px))))
        for v, view in enumerate(views):
            none[v] += not result.valid[v].any()
            invalid[v] += 1 - result.valid[v].mean()
            top = result.hypotheses(v, view.to_map.inverse())[0]
            right[v] += top.grasp is not None and is_correct(top.grasp, list(s.positives))
    return len(samples), none, invalid, right


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sample", type=Path)
    parser.add_argument("models", nargs="+")
    args = parser.parse_args()
    total, none, invalid, right = 0, 0.0, 0.0, 0.0
    for model in args.models:
        n, a, b, c = measure(args.sample, model)
        total, none, invalid, right = total + n, none + a, invalid + b, right + c
    print(f"{total} images ({', '.join(args.models)})")
    print("| view | frames with no valid hypothesis | invalid hypotheses | its own top-1 right |")
    print("|---|---|---|---|")
    for v, name in enumerate(TTA_TRANSFORMS):
        print(
            f"| {name} | {none[v] / total:.2f} | {invalid[v] / total:.2f} | {100 * right[v] / total:.1f} % |"
        )


if __name__ == "__main__":
    main()
