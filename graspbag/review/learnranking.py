"""Learning the learned score of a model (:mod:`graspbag.core.learned`) where labels cost nothing.

The model runs over labelled images (graspbag's synthetic scenes of both kinds, ``graspbag synth``: as
many as one likes, never the images it will be measured on) with the inference it carries (its
test-time transforms, their M x N hypotheses ranked together); every valid hypothesis is one example,
judged right or wrong under the rectangle metric, and the regression is fitted to them.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from graspbag.core.learned import LearnedRanker, examples, fit
from graspbag.core.ranking import RankingConfig
from graspbag.datasets.cornell import GraspSample
from graspbag.errors import ConfigError
from graspbag.model.checkpoint import Checkpoint


@dataclass(frozen=True, slots=True)
class Learned:
    ranker: LearnedRanker
    images: int
    right: int  #: examples judged right
    wrong: int


def learn_ranking(
    ckpt: Checkpoint,
    data: Sequence[Path],
    images: int = 400,
    device: str = "cpu",
    precision: str = "fp32",
    engine: str = "fused",
    seed: int = 0,
    progress: Callable[[int], None] | None = None,
    tta: int | None = None,
) -> Learned:
    """The learned score of ``ckpt``'s hypotheses on up to ``images`` images of the datasets ``data``
    (drawn evenly from each, seeded), with the inference the model carries (``tta`` overrides it)."""
    from graspbag.datasets.cornell_mcap import load_dataset
    from graspbag.model.inference import Predictor, resolve_device
    from graspbag.review.evaluation import evaluate_model

    samples = _draw([load_dataset(d).samples for d in data], images, seed)
    if not samples:
        raise ConfigError(f"--learn-ranking: no labelled images in {', '.join(map(str, data))}")
    predictor = Predictor(
        ckpt.build_for(precision, engine),
        resolve_device(device),
        precision,
        ckpt.ranking(RankingConfig()),
        engine=engine,
    )
    tta = ckpt.trained_with.tta if tta is None else tta
    results = evaluate_model(
        predictor, samples, ckpt.preprocess(), progress=progress, tta=tta, tta_pool=True, with_features=True
    )
    feats = [r.features for r in results if r.features is not None]
    valid = [r.valid for r in results if r.valid is not None]
    right = [list(r.right) for r in results if r.right is not None]
    x, y, frames = examples(feats, valid, right)
    names = ", ".join(Path(d).name for d in data)
    trained_on = (
        f"{len(samples)} images of {names}, the model's inference ({tta} transform(s) ranked together)"
    )
    ranker = fit(x, y, frames, trained_on=trained_on)
    return Learned(ranker, len(samples), int(y.sum()), int((~y).sum()))


def _draw(datasets: Sequence[Sequence[GraspSample]], images: int, seed: int) -> list[GraspSample]:
    """Up to ``images`` samples, as evenly from each dataset as they allow, in a seeded order."""
    rng = random.Random(seed)
    pools = [rng.sample(list(d), len(d)) for d in datasets]
    out: list[GraspSample] = []
    while len(out) < images and any(pools):
        for pool in pools:
            if pool and len(out) < images:
                out.append(pool.pop())
    return out
