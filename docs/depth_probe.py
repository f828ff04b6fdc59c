"""A depth check on the ranking's pick, on images the model never saw (a probe, not a product path).

python3 docs/depth_probe.py SAMPLE_DIR [--model demo] [--tta 1 4 8] [--min-rise-mm 5] [--sheet OUT.png]

The network sees colour only; Cornell records depth beside it (``pcdNNNNd.tiff``, metres). A parallel
grasp closes on something that stands up between the plates: along the closing axis the middle of the
rectangle (the inner half) should be nearer the camera than where the plates go (0.4-0.6 openings out),
the mean of the two ends taken so that the table's slope in an oblique view cancels. This measures that
rise (median-filtered depth, medians over the rectangle's middle half across the plates) and picks:

- *rise, then template*: the best template fit among the valid hypotheses that rise by at least
  ``--min-rise-mm`` (fixed before measuring: 5 mm), the template's pick where none does;
- *template minus rise*: template misfit less the rise in centimetres (each centimetre worth one
  misfit unit; not tuned);
- *highest rise*: the rise alone.

First the rise on the labels themselves (Cornell's positive against its negative rectangles: the area
under the ROC curve), then images right of each pick, with the shipped template pick and the upper
limit from the same evaluation, and how many of the template's wrong picks (where a right hypothesis
was there) match one of Cornell's negative rectangles, a grasp labelled bad. The demo model never saw a real image, so the sample is held out for it.
``--sheet``: the images where the template's pick is wrong and a right hypothesis was there, at the last
``--tta``: Cornell's positive rectangles green, the pick red, the best-fitting right hypothesis blue.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from numpy.typing import NDArray

from graspbag.core.grasp import Grasp
from graspbag.core.metric import polygon_iou
from graspbag.core.ranking import RankingConfig
from graspbag.datasets.cornell import read_cornell
from graspbag.model.checkpoint import load_model
from graspbag.model.config import Precision
from graspbag.model.inference import Predictor
from graspbag.model.shipped import resolve_model
from graspbag.review.evaluation import evaluate_model

ALONG = np.linspace(-0.6, 0.6, 25)  # along the opening, in openings from the centre
ACROSS = np.linspace(-0.25, 0.25, 5)  # along the plates, in plate lengths


def rise_m(depth: NDArray[np.float32], g: Grasp) -> float:
    """How much nearer the camera the rectangle's inner half is than the plates' places, in metres."""
    u, v = g.opening_direction, g.plate_direction
    s, t = np.meshgrid(ALONG, ACROSS, indexing="ij")
    x = g.x_px + s * g.w_px * u[0] + t * g.h_px * v[0]
    y = g.y_px + s * g.w_px * u[1] + t * g.h_px * v[1]
    xi = np.clip(np.rint(x).astype(int), 0, depth.shape[1] - 1)
    yi = np.clip(np.rint(y).astype(int), 0, depth.shape[0] - 1)
    profile = np.median(depth[yi, xi], axis=1)
    inner = np.median(profile[np.abs(ALONG) <= 0.25])
    ends = [np.median(profile[(ALONG >= 0.4)]), np.median(profile[(ALONG <= -0.4)])]
    return float(np.mean(ends) - inner)


def matches_any(g: Grasp, rectangles: list[Any]) -> bool:
    """Whether ``g`` passes the rectangle metric against any of ``rectangles`` (Cornell corners)."""
    for r in rectangles:
        d = abs(g.theta_rad - Grasp.from_corners(r).theta_rad) % math.pi
        if min(d, math.pi - d) <= math.radians(30) and polygon_iou(g.corners(), np.asarray(r)) > 0.25:
            return True
    return False


def auc(pos: list[float], neg: list[float]) -> float:
    p, n = np.asarray(pos)[:, None], np.asarray(neg)[None, :]
    return float(((p > n).sum() + 0.5 * (p == n).sum()) / (p.size * n.size))


def picks(
    hypotheses: list[Any], correct: list[bool], depth: NDArray[np.float32], min_rise: float
) -> dict[str, bool]:
    valid = [(h, c) for h, c in zip(hypotheses, correct, strict=True) if h.valid and h.grasp is not None]
    if not valid:
        return dict.fromkeys(("rise, then template", "template minus rise", "highest rise"), False)
    rise = [rise_m(depth, h.grasp) for h, _ in valid]
    misfit = [h.template for h, _ in valid]
    n = range(len(valid))
    risen = [i for i in n if rise[i] >= min_rise] or list(n)
    return {
        "rise, then template": valid[min(risen, key=lambda i: misfit[i])][1],
        "template minus rise": valid[min(n, key=lambda i: misfit[i] - 100 * rise[i])][1],
        "highest rise": valid[max(n, key=lambda i: rise[i])][1],
    }


def sheet(results: list[Any], path: Path) -> None:
    tiles = []
    for r in results:
        if r.correct[0] or not any(r.correct):
            continue
        pick = r.hypotheses[0].grasp
        right = next(h.grasp for h, c in zip(r.hypotheses, r.correct, strict=True) if c)
        img = cv2.cvtColor(r.sample.read_image(), cv2.COLOR_RGB2BGR)
        for corners, colour, width in [(p, (0, 200, 0), 1) for p in r.sample.positives] + [
            (pick.corners(), (0, 0, 255), 2),
            (right.corners(), (255, 200, 0), 2),
        ]:
            cv2.polylines(img, [np.rint(corners).astype(np.int32)], True, colour, width)
        x0, y0 = (max(0, int(v) - 110) for v in pick.centre)
        tiles.append(cv2.resize(img[y0 : y0 + 220, x0 : x0 + 220], (220, 220)))
    tiles += [np.zeros((220, 220, 3), np.uint8)] * (-len(tiles) % 5)
    rows = [np.hstack(tiles[k : k + 5]) for k in range(0, len(tiles), 5)]
    if rows:
        cv2.imwrite(str(path), np.vstack(rows))
        print(f"wrote {path} ({len(rows) * 5} tiles)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sample", type=Path)
    parser.add_argument("--model", default="demo")
    parser.add_argument("--tta", type=int, nargs="+", default=[1, 4, 8])
    parser.add_argument("--min-rise-mm", type=float, default=5.0)
    parser.add_argument("--sheet", type=Path)
    args = parser.parse_args()
    samples = read_cornell(args.sample).samples
    depths = {s.name: cv2.medianBlur(s.read_depth(), 5) for s in samples}
    pos = [rise_m(depths[s.name], Grasp.from_corners(r)) for s in samples for r in s.positives]
    neg = [rise_m(depths[s.name], Grasp.from_corners(r)) for s in samples for r in s.negatives]
    print(
        f"labels: rise AUC positive > negative {auc(pos, neg):.3f} ({len(pos)} / {len(neg)} rectangles); "
        f"at least {args.min_rise_mm:g} mm: {np.mean(np.asarray(pos) >= args.min_rise_mm / 1e3):.2f} "
        f"of the positives, {np.mean(np.asarray(neg) >= args.min_rise_mm / 1e3):.2f} of the negatives"
    )
    ckpt = load_model(resolve_model(args.model))
    predictor = Predictor(
        ckpt.build().eval(), torch.device("cpu"), Precision.FP32, ckpt.ranking(RankingConfig())
    )
    for tta in args.tta:
        results = evaluate_model(predictor, samples, ckpt.preprocess(), tta=tta, tta_pool=tta > 1)
        right = {"upper limit": 0, "template (the default)": 0}
        for r in results:
            right["upper limit"] += any(r.correct)
            right["template (the default)"] += bool(r.correct and r.correct[0])
            for name, ok in picks(
                r.hypotheses, r.correct, depths[r.sample.name], args.min_rise_mm / 1e3
            ).items():
                right[name] = right.get(name, 0) + bool(ok)
        print(
            f"{args.model}, x{tta}, {len(results)} images: " + ", ".join(f"{k} {v}" for k, v in right.items())
        )
        missed = [r for r in results if any(r.correct) and not r.correct[0]]
        bad = sum(matches_any(r.hypotheses[0].grasp, r.sample.negatives) for r in missed)
        print(
            f"  template's pick wrong, a right one there: {len(missed)}; of those picks {bad} match a negative"
        )
    if args.sheet:
        sheet(results, args.sheet)


if __name__ == "__main__":
    main()
