"""Votes across test-time views against the shipped scores, on images the model never saw.

python3 docs/vote_probe.py SAMPLE_DIR [--model demo] [--tta 8]

The demo model (synthetic scenes only) never saw a real image, so the real sample is held out for it.
With ``--tta N`` views ranked together, each image's valid hypotheses are picked four ways besides the
shipped ones: by how many views have a hypothesis that matches it under the rectangle metric (IoU above
0.25 and angles within 30 degrees, as the evaluation judges), ties by the template misfit; the same
support weighted by each view's best match's fit (1 - misfit); and by the votes of each view's own best
hypothesis. Prints how many images each pick gets right, with the template score (the default), the
consensus score and the upper limit (a right grasp among the hypotheses) from the same evaluation.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from graspbag.core.metric import polygon_iou
from graspbag.core.ranking import RankingConfig
from graspbag.datasets.cornell import read_cornell
from graspbag.model.checkpoint import load_model
from graspbag.model.config import Precision
from graspbag.model.inference import Predictor
from graspbag.model.shipped import resolve_model
from graspbag.review.evaluation import evaluate_model

ANGLE = math.radians(30)


def same_grasp(a: Any, b: Any) -> bool:
    d = abs(a.theta_rad - b.theta_rad) % math.pi
    return min(d, math.pi - d) <= ANGLE and polygon_iou(a.corners(), b.corners()) > 0.25


def picks(hypotheses: list[Any], correct: list[bool], heads: int) -> dict[str, bool]:
    """Whether each vote's pick among the valid hypotheses is right."""
    valid = [(h, c) for h, c in zip(hypotheses, correct, strict=True) if h.valid and h.grasp is not None]
    if not valid:
        return {"most views": False, "views weighted by fit": False, "views' winners' votes": False}
    n, view = len(valid), [h.index // heads for h, _ in valid]  # the maps are view-major
    misfit = np.array([h.template for h, _ in valid])
    agree = np.array(
        [[i == j or same_grasp(valid[i][0].grasp, valid[j][0].grasp) for j in range(n)] for i in range(n)]
    )
    support = [len({view[j] for j in range(n) if agree[i, j]}) for i in range(n)]
    weighted = [
        sum(max(1 - misfit[j] for j in range(n) if agree[i, j] and view[j] == v) for v in set(view)
            if any(agree[i, j] and view[j] == v for j in range(n)))
        for i in range(n)
    ]  # fmt: skip
    winners: dict[int, int] = {}
    for i in range(n):
        if view[i] not in winners or misfit[i] < misfit[winners[view[i]]]:
            winners[view[i]] = i
    votes = [sum(bool(agree[i, j]) for j in winners.values()) for i in range(n)]
    return {
        "most views": valid[min(range(n), key=lambda i: (-support[i], misfit[i]))][1],
        "views weighted by fit": valid[min(range(n), key=lambda i: (-weighted[i], misfit[i]))][1],
        "views' winners' votes": valid[min(range(n), key=lambda i: (-votes[i], misfit[i]))][1],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sample", type=Path)
    parser.add_argument("--model", default="demo")
    parser.add_argument("--tta", type=int, default=8)
    args = parser.parse_args()
    ckpt = load_model(resolve_model(args.model))
    cpu = torch.device("cpu")
    predictor = Predictor(ckpt.build().eval(), cpu, Precision.FP32, ckpt.ranking(RankingConfig()))
    samples = read_cornell(args.sample).samples
    results = evaluate_model(predictor, samples, ckpt.preprocess(), tta=args.tta, tta_pool=True)
    right = {"template (the default)": 0, "consensus": 0, "upper limit": 0}
    for r in results:
        right["template (the default)"] += bool(r.correct and r.correct[0])
        right["consensus"] += bool(r.top1_by_score.get("consensus"))
        right["upper limit"] += any(r.correct)
        for name, ok in picks(r.hypotheses, r.correct, ckpt.config.hypotheses).items():
            right[name] = right.get(name, 0) + bool(ok)
    print(f"{args.model}, x{args.tta}, {len(results)} images: images right by each pick")
    for name, n in right.items():
        print(f"  {name}: {n} ({100 * n / len(results):.0f} %)")


if __name__ == "__main__":
    main()
