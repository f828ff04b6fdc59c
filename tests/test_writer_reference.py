"""Every fixture through ``graspbag run`` gives the hypotheses the writer gave before the run path's CPU
work was rebuilt (``tests/writer_reference.py``): the same heads in the same order, the same validity,
the same grasps to well under a pixel."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from tests.writer_reference import FIXTURES, REFERENCE, SYNTHETIC, hypotheses_of, run_fixture

#: (x, y, theta, h, w, template, nll, peak): float rounding (the reference ranked in float32), far below
#: what a user could see (measured: at most 2e-4 px, 2e-6 rad, 8e-5 in the NLL)
TOLERANCE = (2e-3, 2e-3, 1e-4, 2e-3, 2e-3, 1e-4, 5e-4, 1e-6)


def _differences(ref: list[Any], got: list[Any], where: str) -> list[float]:
    assert [h[:3] for h in got] == [h[:3] for h in ref], f"{where}: heads, ranks or validity differ"
    worst = [0.0] * len(TOLERANCE)
    for a, b in zip(ref, got, strict=True):
        for i, (x, y) in enumerate(zip(a[3:], b[3:], strict=True)):
            if x is None or y is None:
                assert x is y, f"{where} head {a[0]}: field {i} present in one only"
                continue
            d = abs(x - y)
            if i == 2:  # theta: pi-periodic
                d = min(d, abs(d - math.pi))
            worst[i] = max(worst[i], d)
    return worst


@pytest.mark.parametrize(
    ("name", "extra"),
    [
        *((name, ()) for name in FIXTURES),
        (SYNTHETIC, ()),
        # Decoding, ranking and building spread over stage threads (the ranking in chunks of a batch).
        (SYNTHETIC, ("--io-threads", "3", "--batch-size", "7")),
    ],
    ids=lambda v: " ".join(v) if isinstance(v, tuple) else v,
)
def test_the_same_hypotheses_as_the_reference_writer(
    name: str, extra: tuple[str, ...], tmp_path: Path
) -> None:
    reference = json.loads(REFERENCE.read_text())["fixtures"][name]
    got = hypotheses_of(run_fixture(name, tmp_path, *extra))
    assert sorted(got) == sorted(reference)
    worst = [0.0] * len(TOLERANCE)
    for topic, frames in reference.items():
        assert [f[0] for f in got[topic]] == [f[0] for f in frames], f"{topic}: frames differ"
        for ref, new in zip(frames, got[topic], strict=True):
            d = _differences(ref[1:], new[1:], f"{name} {topic} @ {ref[0]}")
            worst = [max(a, b) for a, b in zip(worst, d, strict=True)]
    assert all(w <= t for w, t in zip(worst, TOLERANCE, strict=True)), (worst, TOLERANCE)
