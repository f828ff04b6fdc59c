"""Every fixture through ``graspbag run`` gives the hypotheses the writer gave before the run path's CPU
work was rebuilt (``tests/writer_reference.py``): the same heads in the same order, the same validity,
the same grasps to well under a pixel."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from tests.writer_reference import FIXTURES, REFERENCE, SYNTHETIC, baseline_path, hypotheses_of, run_fixture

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


@pytest.mark.parametrize("name", FIXTURES)
def test_the_committed_baselines_are_the_references_top1(name: str) -> None:
    """fixtures/baselines hold the reference's top-ranked hypothesis of every frame (as rounded by
    ``graspbag baseline``): one oracle, the baselines its projection into the compare format."""
    reference = json.loads(REFERENCE.read_text())["fixtures"][name]
    [recording] = json.loads(baseline_path(name).read_text())["recordings"]
    assert recording["run"]["precision"] == "fp32" and recording["run"]["model_label"].startswith("synthetic")
    expected = {
        topic.removeprefix("/graspbag").removesuffix("/hypotheses"): [_baseline_row(f) for f in frames]
        for topic, frames in reference.items()
    }
    assert sorted(recording["topics"]) == sorted(expected)
    for topic, frames in expected.items():
        got = recording["topics"][topic]
        assert [g[:2] for g in got] == [f[:2] for f in frames], topic  # stamps and valid hypotheses
        for g, f in zip(got, frames, strict=True):
            assert g[2:] == (pytest.approx(f[2:], abs=0.006) if f[1] else f[2:]), (topic, g[0])


def _baseline_row(frame: list[Any]) -> list[Any]:
    """A reference frame as a baseline row: stamp, valid hypotheses, then the top grasp or its reason."""
    stamp, top, *rest = frame
    valid = sum(h[2] == "valid" for h in [top, *rest])
    return [stamp, valid, *top[3:8]] if top[2] == "valid" else [stamp, valid, top[2]]
