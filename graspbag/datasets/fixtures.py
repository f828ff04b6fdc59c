"""Where the shipped fixture recordings are (the repository's ``fixtures/`` beside the package)."""

from __future__ import annotations

from pathlib import Path

from graspbag.errors import RecordingError

DEFAULT_FIXTURE = "foxglove_protobuf.mcap"


def fixtures_dir() -> Path:
    return Path(__file__).resolve().parents[2] / "fixtures"  # graspbag/datasets/fixtures.py


def shipped_fixture(name: str = DEFAULT_FIXTURE) -> Path:
    path = fixtures_dir() / name
    if not path.exists():
        raise RecordingError(
            f"no INPUT given and the fixture {path} is not there (it ships with a source "
            "checkout installed with pip install -e .); name a recording to process"
        )
    return path
