"""The shipped demo checkpoint: synthetic-data demo weights, not for real robots."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner
from graspbag.cli.main import cli

from graspbag.core.metric import top1_agreement
from graspbag.datasets.cornell import read_cornell
from graspbag.datasets.preprocess import PreprocessConfig
from graspbag.datasets.synth import SynthConfig, generate
from graspbag.model.checkpoint import load_checkpoint
from graspbag.model.inference import Predictor
from graspbag.model.shipped import DEMO_LABEL, demo_checkpoint
from graspbag.review.evaluation import evaluate_model, summarise
from tests.helpers import bf16_kernels


@pytest.fixture(scope="module")
def unseen(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Objects and views the demo model never saw: another seed than its training data (seed 1)."""
    out = tmp_path_factory.mktemp("unseen") / "synth"
    generate(out, SynthConfig(objects_per_class=1, views=2, seed=4242))
    return out


def test_demo_checkpoint_is_small_labelled_and_loads() -> None:
    path = demo_checkpoint()
    assert path.stat().st_size <= 10_000_000
    ckpt = load_checkpoint(path)
    assert ckpt.provenance["label"] == DEMO_LABEL
    assert ckpt.training_state is None
    assert ckpt.config.hypotheses == 5
    ckpt.build()


def test_demo_model_finds_grasps_on_unseen_synthetic_images(unseen: Path) -> None:
    ckpt = load_checkpoint(demo_checkpoint())
    pre = PreprocessConfig(crop_px=350, input_px=ckpt.config.input_px, map_px=ckpt.config.map_px)
    samples = read_cornell(unseen).samples
    results = evaluate_model(Predictor(ckpt.build(), torch.device("cpu")), samples, pre)
    fold = summarise(0, results)
    assert fold.images == 16
    assert fold.top1 >= 0.5, fold  # measured: see docs/demo-model.md
    assert fold.upper >= fold.top1


@bf16_kernels()
def test_bf16_agrees_with_fp32(unseen: Path) -> None:
    """Reduced precision must not change the answers: top-1 grasps agree on the small case."""
    ckpt = load_checkpoint(demo_checkpoint())
    pre = PreprocessConfig(crop_px=350, input_px=ckpt.config.input_px, map_px=ckpt.config.map_px)
    samples = read_cornell(unseen).samples
    tops = {}
    for precision in ("fp32", "bf16"):
        results = evaluate_model(Predictor(ckpt.build(), torch.device("cpu"), precision), samples, pre)
        tops[precision] = [r.hypotheses[0].grasp for r in results]
    assert top1_agreement(tops["fp32"], tops["bf16"]) >= 15 / 16


def test_the_readme_main_command(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(cli, ["run", "--summary-json", "s.json"])
    assert result.exit_code == 0, result.output
    assert "running the shipped fixture foxglove_protobuf.mcap with the demo model" in result.output
    assert (tmp_path / "foxglove_protobuf.graspbag.mcap").is_file()
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["complete"] and summary["frames_failed"] == 0 and summary["frames_ok"] == 12
    # --precision auto: bf16 where the CPU computes it natively (AMX or AVX-512 BF16: the kernel's CPU
    # flags, read here independently of torch), else fp32.
    flags: set[str] = set()
    with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
        for line in f:
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break
    native = bool(flags & {"amx_tile", "avx512_bf16"})
    assert summary["precision"] == ("bf16" if native else "fp32"), flags & {"amx_tile", "avx512_bf16"}
