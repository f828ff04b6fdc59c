"""The shipped cornell-sample model: selectable by name, labelled, with its too-wide gate, and doing
better than the synthetic-only demo model on real Cornell images."""

from __future__ import annotations

import json
from pathlib import Path

from click.testing import CliRunner
from graspbag.cli.main import cli

from graspbag.model.checkpoint import load_checkpoint
from graspbag.model.shipped import CORNELL_SAMPLE_LABEL, resolve_model


def test_it_ships_with_its_label_and_gate() -> None:
    path = resolve_model("cornell-sample")
    assert path.stat().st_size <= 10_000_000
    ckpt = load_checkpoint(path)
    assert ckpt.provenance["label"] == CORNELL_SAMPLE_LABEL
    assert ckpt.provenance["data_images"] == 50 and ckpt.provenance["fold"] == -1
    import torch

    assert ckpt.training_state is None
    assert {v.dtype for v in ckpt.state_dict.values() if v.is_floating_point()} == {torch.float16}
    gate = ckpt.trained_with
    assert gate.widest_positive_px is not None and gate.max_opening_px == round(
        gate.widest_positive_px * 1.25, 1
    )
    assert "object-wise 5-fold CV" in ckpt.provenance["measured"]


def _top1(sample: Path, model: str, tmp_path: Path) -> float:
    out = tmp_path / f"{model}.json"
    result = CliRunner().invoke(
        cli, ["evaluate", str(sample), "--model", model, "--whole", "--device", "cpu", "--json", str(out)]
    )
    assert result.exit_code == 0, result.output
    return float(json.loads(out.read_text())["mean"]["top1"])


def test_it_beats_the_demo_model_on_real_images(cornell_sample: Path, tmp_path: Path) -> None:
    # These are its training images: a check that the shipped file works end to end, not a measure of
    # generalisation (docs/real-model.md has the object-wise cross-validation).
    real, demo = _top1(cornell_sample, "cornell-sample", tmp_path), _top1(cornell_sample, "demo", tmp_path)
    assert real >= 0.5 and real > demo
