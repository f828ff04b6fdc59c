"""Shared test helpers: the real Cornell sample beside the checkout (skipped when absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
CORNELL_SAMPLE = SHARED / "data" / "cornell-sample"


@pytest.fixture(scope="session")
def cornell_sample() -> Path:
    if not (CORNELL_SAMPLE / "01").is_dir():
        pytest.skip(
            f"the real Cornell sample is not at {CORNELL_SAMPLE} (CI has ../shared beside the checkout)"
        )
    return CORNELL_SAMPLE
