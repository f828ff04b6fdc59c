"""The ensemble as teacher: a copy of a Cornell-format directory whose positives are its own and the
teacher's top pooled test-time hypotheses, to fine-tune a single pass on (docs/real-model.sh
STAGE=ensemble, recipe "distill").

    python3 docs/distill.py SAMPLE_DIR OUT_DIR [--teacher demo] [--tta 8] [--top 3]

The teacher is a model that saw none of SAMPLE_DIR's images (the demo model: synthetic data only), so
its predictions on test images tell a fine-tune nothing about their labels; the images, z.txt, the
negatives and every other file are copied as they are.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np
import torch

from graspbag.core.ranking import RankingConfig
from graspbag.datasets.cornell import read_cornell
from graspbag.model.checkpoint import load_checkpoint
from graspbag.model.inference import Predictor
from graspbag.model.shipped import resolve_model


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sample", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--teacher", default="demo")
    ap.add_argument("--tta", type=int, default=8)
    ap.add_argument("--top", type=int, default=3, help="the teacher's best valid hypotheses added per image")
    a = ap.parse_args()
    shutil.copytree(a.sample, a.out, dirs_exist_ok=True)
    ckpt = load_checkpoint(resolve_model(a.teacher))
    predictor = Predictor(ckpt.build_for("fp32"), torch.device("cpu"), "fp32", ckpt.ranking(RankingConfig()))
    added = 0
    for sample in read_cornell(a.sample).samples:
        image = sample.read_image()
        prepared, _, ranked = predictor.predict_augmented([image], ckpt.preprocess(), a.tta, pool=True)
        hyps = [h for h in ranked.hypotheses(0, prepared[0].to_map.inverse()) if h.grasp is not None][: a.top]
        rects = [*sample.positives, *(h.grasp.corners() for h in hyps if h.grasp is not None)]
        [path] = list(a.out.rglob(f"{sample.name}cpos.txt"))
        path.write_text("".join(f"{x:.2f} {y:.2f}\n" for r in rects for x, y in np.asarray(r).reshape(4, 2)))
        added += len(hyps)
    print(
        f"{a.out}: {added} teacher rectangles added to the positives ({a.teacher}, x{a.tta} pooled, top {a.top})"
    )


if __name__ == "__main__":
    main()
