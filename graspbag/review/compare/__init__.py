"""``graspbag compare``: two runs over the same recordings, frame by frame — what changed, and gates.

Inputs are ``graspbag run`` outputs (two files, or two directories whose ``*.graspbag.mcap`` files are
paired by relative path) or, on the BASE side, a baseline JSON from ``graspbag baseline``. Frames are
paired by (source topic, image stamp). For each pair:

- **top-1 agreement**: both top-ranked hypotheses are grasps that match under the rectangle metric
  (IoU > 0.25 and angle difference <= 30 degrees: :func:`graspbag.core.metric.match_grasp`, the code of
  evaluation), or both are "no grasp"; the agreement is over every BASE frame, so a frame missing
  from NEW counts against it;
- for pairs with two grasps: IoU, angle difference and centre shift;
- validity flips (grasp → no grasp, no grasp → grasp) with the "no grasp" reasons;
- hypotheses: how many are valid per frame, and rank changes of the hypotheses that match;
- latency per stage (from ``/graspbag/latency``), and what differs in the run metadata.
"""

from graspbag.review.compare.metrics import Comparison, Disagreement, Gates, Tally
from graspbag.review.compare.outputs import markdown, write_diff
from graspbag.review.compare.pairing import compare, pair_sides
from graspbag.review.compare.sides import (
    Frame,
    Hyp,
    Side,
    baseline_of,
    dump_baseline,
    load_sides,
    read_baseline,
    read_output,
)

__all__ = [
    "Comparison",
    "Disagreement",
    "Frame",
    "Gates",
    "Hyp",
    "Side",
    "Tally",
    "baseline_of",
    "compare",
    "dump_baseline",
    "load_sides",
    "markdown",
    "pair_sides",
    "read_baseline",
    "read_output",
    "write_diff",
]
