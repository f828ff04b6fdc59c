"""The evaluation module on its own: the JSON form of a hypothesis, and the top-1 / lower / upper
arithmetic of paper Tables 1 and 2."""

from __future__ import annotations

import math

import numpy as np

from graspbag.core.grasp import Grasp
from graspbag.core.ranking import Hypothesis, NoGrasp
from graspbag.datasets.cornell import GraspSample
from graspbag.io.outputs import hypothesis_record
from graspbag.review.evaluation import ImageResult, summarise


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
    return ImageResult(sample, hyps, correct, {"template": correct[0], "nll": False, "peak": correct[-1]})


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
    assert fold.top1_by_score == {"template": 0.5, "nll": 0.0, "peak": 0.25}
    empty = summarise(0, [])
    assert empty.images == 0 and math.isnan(empty.top1)
