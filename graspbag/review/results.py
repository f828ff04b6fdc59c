"""The record of one evaluated image, which the evaluation makes and its outputs draw."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from graspbag.core.ranking import Hypothesis
from graspbag.datasets.cornell import GraspSample


@dataclass(frozen=True, slots=True)
class ImageResult:
    """One evaluated image: its hypotheses best first (image pixels) and which are correct."""

    sample: GraspSample
    hypotheses: list[Hypothesis]
    correct: list[bool]  #: per hypothesis, in ``hypotheses`` order
    top1_by_score: dict[str, bool]
    maps: NDArray[np.float32] | None = None  #: (M, m, m), kept for figures
    #: per map (head order): the learned score's features, validity and verdict (for learning it)
    features: NDArray[np.float64] | None = None
    valid: NDArray[np.bool_] | None = None
    right: NDArray[np.bool_] | None = None
