"""The FCRN's pooled hypotheses re-ranked with a second opinion: the GG-CNN-style anchor's quality at each
hypothesis's centre, measured nested (``STAGE=anchor-rerank bash docs/real-model.sh SAMPLE OUT``).

Score of a hypothesis: ``-rank / (M x N) + lam * quality``, ``rank`` the FCRN's own (template) ranking
and ``quality`` the anchor's smoothed quality map at the hypothesis's centre (its plain crop; 0 outside).
``lam`` is chosen per held-out half on that half's three inner folds (the inner-fold FCRN models of
``STAGE=nested`` and the inner-fold anchors of this stage; ties to the smaller ``lam``), then applied to
the held-out half with the models trained on all of the other half. ``lam = 0`` is today's ranking.

    python3 docs/anchor_rerank.py SAMPLE OUT N    # N test-time transforms
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from graspbag.core.metric import MetricConfig, is_correct
from graspbag.core.qualitymaps import smoothed
from graspbag.core.ranking import RankingConfig
from graspbag.datasets.cornell import GraspSample, read_cornell
from graspbag.datasets.splits import SplitKind
from graspbag.model.checkpoint import load_model
from graspbag.model.config import ESTIMATE
from graspbag.model.graspmaps import load_quality_map_model
from graspbag.model.inference import Predictor, tta_views, view_pixels
from graspbag.model.training import split_samples

LAMBDAS = (0.0, 0.125, 0.25, 0.5, 1.0, 2.0)
Image = list[tuple[float, float, bool]]  #: per valid hypothesis: rank / count, anchor quality, right


def hypotheses(fcrn: Path, anchor: Path, test: list[GraspSample], transforms: int) -> list[Image]:
    """Each test image's valid FCRN hypotheses with the anchor's quality and whether they are right."""
    qm = load_quality_map_model(anchor)
    anet, apre = qm.build_for("fp32", "onnxruntime"), qm.preprocess()
    ck = load_model(fcrn)
    pre = ck.preprocess()
    cpu = torch.device("cpu")
    pred = Predictor(ck.build_for("fp32", "fused"), cpu, "fp32", ck.ranking(RankingConfig()))
    out = []
    for s in test:
        im = s.read_image()
        prep, _, res = pred.predict_augmented([im], pre, transforms, pool=True)
        hyps = res.hypotheses(0, prep[0].to_map.inverse())
        plain = tta_views(apre, im.shape[1], im.shape[0], 1)
        maps = anet(torch.from_numpy(view_pixels(im, plain, apre.input_px))).numpy()
        quality = smoothed(maps, qm.contract.decode)[0][0]
        image: Image = []
        for h in hyps:
            if not h.valid or h.grasp is None:
                continue
            g = plain[0].to_map.apply_grasp(h.grasp)
            r, c = round(g.y_px), round(g.x_px)
            inside = 0 <= r < quality.shape[0] and 0 <= c < quality.shape[1]
            right = is_correct(h.grasp, list(s.positives), MetricConfig())
            image.append((h.rank / len(hyps), float(quality[r, c]) if inside else 0.0, bool(right)))
        out.append(image)
    return out


def top1(images: list[Image], lam: float) -> float:
    """Percent of images whose best-scored hypothesis is right (no valid hypothesis: wrong)."""
    return 100 * float(np.mean([max(i, key=lambda h: -h[0] + lam * h[1])[2] if i else False for i in images]))


def main(sample: Path, out: Path, transforms: int) -> None:
    samples = tuple(read_cornell(sample).samples)
    held_total, today_total, count = 0.0, 0.0, 0
    for half in (0, 1):
        inner: list[Image] = []
        for fold in range(3):
            test = split_samples(samples, SplitKind.OBJECT, fold, 0, half).test
            fcrn, anchor = out / f"n{half}-synthinit-f{fold}.pt", out / f"anchor-h{half}-f{fold}.onnx"
            inner += hypotheses(fcrn, anchor, test, transforms)
        scores = {lam: top1(inner, lam) for lam in LAMBDAS}
        chosen = max(LAMBDAS, key=lambda lam: (round(scores[lam], 6), -lam))
        test = split_samples(samples, SplitKind.OBJECT, ESTIMATE, 0, half).test
        held = hypotheses(
            out / f"n{half}-selected.pt", out / f"ggcnn-synthinit-h{half}.onnx", test, transforms
        )
        a, b = top1(held, chosen), top1(held, 0.0)
        inner_text = ", ".join(f"{lam:g}: {v:.1f}" for lam, v in scores.items())
        print(
            f"half {half}, x{transforms}: inner folds ({len(inner)} images) {inner_text}; chosen {chosen:g}"
        )
        print(f"  held out ({len(held)} images): re-ranked {a:.1f} %, today's ranking {b:.1f} %")
        held_total, today_total, count = (
            held_total + a * len(held),
            today_total + b * len(held),
            count + len(held),
        )
    print(
        f"x{transforms} nested estimate: re-ranked {held_total / count:.1f} %, today {today_total / count:.1f} %"
    )


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]))
