"""Shared test helpers: the real Cornell sample beside the checkout (skipped when absent)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
CORNELL_SAMPLE = SHARED / "data" / "cornell-sample"


@pytest.fixture(scope="session")
def cornell_sample() -> Path:
    if not (CORNELL_SAMPLE / "01").is_dir():
        pytest.skip(
            f"the real Cornell sample is not at {CORNELL_SAMPLE} (CI has ../shared beside the checkout)"
        )
    return CORNELL_SAMPLE


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small random-weight checkpoint: fast, and enough to exercise every output."""
    from graspbag.checkpoint import save_checkpoint
    from graspbag.model import Fcrn, ModelConfig

    torch.manual_seed(0)
    model = Fcrn(ModelConfig(backbone="resnet18", encoder_stages=3, hypotheses=3, input_px=64))
    return save_checkpoint(tmp_path_factory.mktemp("model") / "tiny.pt", model, {"split": "image", "fold": 0})
