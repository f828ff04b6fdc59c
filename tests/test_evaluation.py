"""The evaluation module on its own: the JSON form of a hypothesis, and the top-1 / lower / upper
arithmetic of paper Tables 1 and 2."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from graspbag.core.beliefmaps import BeliefMapConfig, encode
from graspbag.core.grasp import Grasp
from graspbag.core.ranking import Hypothesis, NoGrasp, RankingConfig
from graspbag.datasets.cornell import GraspSample
from graspbag.datasets.preprocess import PreprocessConfig
from graspbag.errors import ConfigError
from graspbag.io.outputs import hypothesis_record
from graspbag.model.inference import TTA_TRANSFORMS, Predictor, map_back, prepare, tta_transform
from graspbag.review.evaluation import summarise
from graspbag.review.results import ImageResult
from tests import hostile


def hyp(rank: int, valid: bool = True) -> Hypothesis:
    g = Grasp(10.0, 20.0, 0.5, 8.0, 30.0) if valid else None
    return Hypothesis(
        rank,
        rank,
        1.5 if valid else math.nan,
        0.9,
        0.1 if valid else math.inf,
        NoGrasp.VALID if valid else NoGrasp.ONE_BLOB,
        g,
    )


def test_a_hypothesis_record_leaves_out_what_does_not_exist() -> None:
    good = hypothesis_record(hyp(0), correct=True)
    assert set(good) == {"index", "rank", "valid", "peak", "nll", "template", "grasp", "correct"}
    assert good["grasp"]["corners"][0].keys() == {"x", "y"} and len(good["grasp"]["corners"]) == 4
    bad = hypothesis_record(hyp(1, valid=False))
    assert set(bad) == {"index", "rank", "valid", "peak", "reason"} and bad["reason"] == "one blob"


def _result(correct: list[bool], valid: list[bool]) -> ImageResult:
    sample = GraspSample(image_id=1, positives=np.zeros((1, 4, 2)), negatives=np.zeros((0, 4, 2)))
    hyps = [hyp(k, v) for k, v in enumerate(valid)]
    by_score = {"template": correct[0], "nll": False, "peak": correct[-1], "consensus": correct[1]}
    return ImageResult(sample, hyps, correct, by_score)


def test_top1_lower_and_upper() -> None:
    results = [
        _result([True, False, False], [True, True, True]),  # top right
        _result([False, True, False], [True, True, False]),  # another right: upper only
        _result([False, False, False], [False, False, False]),  # nothing
        _result([True, True, True], [True, True, True]),
    ]
    fold = summarise(3, results)
    assert fold.images == 4 and fold.fold == 3
    assert fold.top1 == 0.5  # images 0 and 3
    assert fold.upper == 0.75  # 0, 1 and 3
    assert fold.lower == 5 / 12  # every hypothesis counted
    assert fold.no_grasp_rate == 4 / 12
    assert fold.top1_by_score == {"template": 0.5, "nll": 0.0, "peak": 0.25, "consensus": 0.5}
    empty = summarise(0, [])
    assert empty.images == 0 and math.isnan(empty.top1)


@pytest.mark.parametrize("name", TTA_TRANSFORMS)
def test_a_transformed_inputs_maps_map_back_onto_the_plain_crops(name: str) -> None:
    """The belief map of a grasp seen through a test-time transform, mapped back, is the plain crop's
    map of the same grasp: the crop maps onto itself and the resampling is exact."""
    pre = PreprocessConfig(input_px=128, map_px=64)
    grasp = Grasp(290.0, 260.0, 0.4, 20.0, 45.0)
    plain = pre.to_map(640, 480)
    moved = pre.to_map(640, 480, tta_transform(name, 640, 480))
    config = BeliefMapConfig(map_px=64)
    seen = encode(grasp, moved, config)
    back = map_back(seen[None], plain, moved, 64)[0]
    assert np.abs(back - encode(grasp, plain, config)).max() < 1e-5
    if name != "identity":
        assert np.abs(seen - encode(grasp, plain, config)).max() > 0.5  # the transform moved it


def test_an_unknown_transform_is_refused() -> None:
    with pytest.raises(ConfigError, match="unknown test-time transform 'shear'"):
        tta_transform("shear", 640, 480)


def test_one_transform_is_the_plain_prediction(tiny_model: Path) -> None:
    """--tta 1 is the plain path; --tta 2 averages in the mirror image's maps (different values)."""
    from graspbag.model.checkpoint import load_checkpoint

    ckpt = load_checkpoint(tiny_model)
    predictor = Predictor(ckpt.build(), torch.device("cpu"), "fp32", ckpt.ranking(RankingConfig()))
    pre = ckpt.preprocess()
    images = [hostile.picture(s) for s in (1, 2)]
    maps, _ = predictor.predict([prepare(im, pre) for im in images])
    _, once, _ = predictor.predict_augmented(images, pre, 1)
    _, twice, _ = predictor.predict_augmented(images, pre, 2)
    assert torch.allclose(maps, once)
    assert not torch.allclose(maps, twice, atol=1e-4)
    with pytest.raises(ConfigError, match=r"--tta must be 1\.\.8, got 9"):
        predictor.predict_augmented(images, pre, 9)


def test_pooled_transforms_keep_every_head_of_every_transform(tiny_model: Path) -> None:
    """--tta-pool ranks M x N hypotheses: the plain crop's M maps, then each transform's M mapped
    back; their mean is the averaged prediction, and the ranking sees all of them."""
    from graspbag.model.checkpoint import load_checkpoint

    ckpt = load_checkpoint(tiny_model)
    predictor = Predictor(ckpt.build(), torch.device("cpu"), "fp32", ckpt.ranking(RankingConfig()))
    pre, m = ckpt.preprocess(), ckpt.config.hypotheses
    images = [hostile.picture(s) for s in (1, 2)]
    plain, _ = predictor.predict([prepare(im, pre) for im in images])
    _, averaged, _ = predictor.predict_augmented(images, pre, 4)
    _, pooled, result = predictor.predict_augmented(images, pre, 4, pool=True)
    assert pooled.shape == (2, 4 * m, pre.map_px, pre.map_px)
    assert torch.allclose(pooled[:, :m], plain)
    assert torch.allclose(pooled.reshape(2, 4, m, pre.map_px, pre.map_px).mean(dim=1), averaged, atol=1e-6)
    assert result.valid.shape == (2, 4 * m)
