"""Shared fixtures: the real Cornell sample beside the checkout (skipped when absent), a CPU without bf16
(forced), a tiny random-weight model; the fused engine pinned (GRASPBAG_ENGINE). Helper functions live in tests/helpers.py."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# graspbag run's default engine is auto (the fastest here, measured): the suite's frame-exact
# comparisons pin the fused one, in this process and the graspbag processes it starts. The tests of the
# default itself take the variable away (tests/test_autoengine.py).
os.environ["GRASPBAG_ENGINE"] = "fused"

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
CORNELL_SAMPLE = SHARED / "data" / "cornell-sample"


@pytest.fixture(scope="session")
def cornell_sample() -> Path:
    if not (CORNELL_SAMPLE / "01").is_dir():
        pytest.skip(
            f"the real Cornell sample is not at {CORNELL_SAMPLE} (CI has ../shared beside the checkout)"
        )
    return CORNELL_SAMPLE


@pytest.fixture
def no_bf16(monkeypatch: pytest.MonkeyPatch) -> str:
    """This process sees a CPU without bf16 convolutions (whatever the real one has): the fallback
    branch runs on every machine. Returns the reason the CPU reports."""
    from graspbag.model import precision

    reason = "Test CPU (torch CPU capability AVX2) has no bf16 convolution kernels"
    monkeypatch.setattr(precision, "cpu_bf16", lambda: precision.Support(False, reason))
    monkeypatch.setattr(precision, "native_bf16", lambda: False)
    return reason


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small random-weight checkpoint: fast, and enough to exercise every output."""
    import torch

    from graspbag.model.checkpoint import save_checkpoint
    from graspbag.model.config import ModelConfig
    from graspbag.model.network import Fcrn

    torch.manual_seed(0)
    model = Fcrn(ModelConfig(backbone="resnet18", encoder_stages=3, hypotheses=3, input_px=64))
    return save_checkpoint(tmp_path_factory.mktemp("model") / "tiny.pt", model, {"split": "image", "fold": 0})
