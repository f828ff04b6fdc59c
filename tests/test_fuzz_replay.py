"""Every input the fuzzers found (tests/data/fuzz/<target>/, each a bug fixed) and every seed, replayed
through its target: each ends as a result or as one of graspbag's own errors. The image inputs run in
a process whose peak memory is checked (one was a 115-byte PNG that made the decoder take 3.4 GB)."""

from __future__ import annotations

import resource
import subprocess
import sys
from pathlib import Path

import pytest

from fuzz.targets import TARGETS, replay, seeds

ROOT = Path(__file__).resolve().parents[1]
FOUND = sorted((ROOT / "tests" / "data" / "fuzz").glob("*/*"))


@pytest.mark.parametrize("path", FOUND, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_a_found_input_ends_as_a_result_or_graspbags_own_error(path: Path) -> None:
    replay(path.parent.name, path.read_bytes())


def _address_space() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (6 << 30, 6 << 30))  # a regression cannot take the machine


@pytest.mark.parametrize("path", [p for p in FOUND if p.parent.name == "images"], ids=lambda p: p.name)
def test_a_found_image_stays_within_its_memory(path: Path) -> None:
    """Peak memory, not only the outcome: under an address-space limit an oversized allocation fails
    cleanly and the input would end as an error either way."""
    # VmHWM, the process's own high-water mark (ru_maxrss would start from the forking suite's).
    code = (
        f"from fuzz.targets import replay; replay('images', open({str(path)!r}, 'rb').read()); "
        "print(next(int(l.split()[1]) // 1024 for l in open('/proc/self/status') if l.startswith('VmHWM')))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, preexec_fn=_address_space
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert int(done.stdout.split()[-1]) < 400, f"peak memory {done.stdout.split()[-1]} MB"


@pytest.mark.parametrize("target", sorted(TARGETS))
def test_every_seed_runs_through_its_target(target: str) -> None:
    found = seeds(target)
    assert found
    for data in found:
        replay(target, data)


def test_the_regression_inputs_cover_what_was_found() -> None:
    """One input per fixed bug at least: the ros1 decoder error, the baseline row, the PNG chunk."""
    assert {p.parent.name for p in FOUND} >= {"ros1", "checkpoint", "images"}


def test_the_ci_step_runs_every_target_a_fixed_number_of_times() -> None:
    from fuzz.__main__ import CI_RUNS

    assert set(CI_RUNS) == set(TARGETS) and all(n > 0 for n in CI_RUNS.values())


def test_line_coverage_of_a_corpus_counts_the_targets_module(tmp_path: Path) -> None:
    pytest.importorskip("coverage", reason="coverage.py comes with the [fuzz] extra")
    from fuzz.__main__ import line_coverage

    (tmp_path / "empty").write_bytes(b"")
    empty = line_coverage("cornell", tmp_path)["graspbag.datasets.cornell"]
    for i, data in enumerate(seeds("cornell")):
        (tmp_path / f"seed-{i}").write_bytes(data)
    seeded = line_coverage("cornell", tmp_path)["graspbag.datasets.cornell"]
    assert 0 < empty < seeded <= 100
