"""The shipped cornell-sample model: selectable by name, labelled, with its too-wide gate, and doing
better than the synthetic-only demo model on real Cornell images."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner
from graspbag.cli.main import cli

from graspbag.model.checkpoint import load_checkpoint
from graspbag.model.shipped import CORNELL_SAMPLE_LABEL, CORNELL_SAMPLE_X4_LABEL, resolve_model

REAL = ("cornell-sample", "cornell-sample-x4")  #: the shipped models trained on the real sample


def test_it_ships_with_its_label_and_gate() -> None:
    path = resolve_model("cornell-sample")
    assert path.stat().st_size <= 10_000_000
    ckpt = load_checkpoint(path)
    assert ckpt.provenance["label"] == CORNELL_SAMPLE_LABEL
    assert ckpt.provenance["data_images"] == 50 and ckpt.provenance["fold"] == -1
    import torch

    assert ckpt.training_state is None
    assert {v.dtype for v in ckpt.state_dict.values() if v.is_floating_point()} == {torch.float16}
    # What held-out objects measure of it: the nested estimate, with the inference it holds for.
    assert "nested object-wise CV" in ckpt.provenance["measured"]
    assert "with the single pass and a frame with no grasp fitted again" in ckpt.provenance["measured"]
    # its default decoding (docs/real-model.md: "Frames with no grasp")
    assert ckpt.trained_with.refit_no_grasp
    assert "with 4 test-time transforms" in ckpt.provenance["measured"]  # the user's levers, measured
    # the EfficientNet-Lite0 chain at 256 px (docs/real-model.md: "The chain at larger inputs")
    assert ckpt.trained_with.tta == 1 and ckpt.config.backbone == "efficientnet_lite0"
    assert ckpt.config.input_px == 256


def test_the_x4_model_ships_with_every_view_a_trained_pose() -> None:
    """cornell-sample-x4: the same recipe trained with every turn and the mirror (so that each test-time
    view is a pose it knows), four views ranked together with the refit, the figures it holds for."""
    import torch

    path = resolve_model("cornell-sample-x4")
    assert path.stat().st_size <= 10_000_000
    ckpt, plain = load_checkpoint(path), load_checkpoint(resolve_model("cornell-sample"))
    assert ckpt.provenance["label"] == CORNELL_SAMPLE_X4_LABEL and ckpt.training_state is None
    assert {v.dtype for v in ckpt.state_dict.values() if v.is_floating_point()} == {torch.float16}
    assert ckpt.trained_with.tta == 4 and ckpt.trained_with.refit_no_grasp
    assert ckpt.config == plain.config and ckpt.provenance["data_images"] == 50
    augment = ckpt.provenance["train_config"]["augment"]
    assert augment["max_rotation_deg"] == 180 and augment["flip"], augment
    measured = ckpt.provenance["measured"]
    assert "with 4 test-time transforms ranked together (--tta 4) and a frame with no grasp" in measured
    assert "five object-wise folds" in measured and "recipe lite0-chain-256-circle" in measured
    # no path of the machine that trained it: what it was trained on, by name
    assert ckpt.provenance["data"] == "cornell-sample" and "/" not in ckpt.provenance["init"]


@pytest.mark.parametrize("name", REAL)
def test_its_gate_lets_every_real_positive_through_and_refuses_wider(cornell_sample: Path, name: str) -> None:
    """The stored widest positive is the widest of the sample's own rectangles; a belief map of a grasp
    that wide decodes, one half as wide again is refused as too wide, with the model's own ranking."""
    from graspbag.core.beliefmaps import render_map_grasp
    from graspbag.core.grasp import Grasp
    from graspbag.core.ranking import NoGrasp, RankingConfig, decode_map
    from graspbag.core.transforms import Affine
    from graspbag.datasets.cornell import read_cornell

    ckpt = load_checkpoint(resolve_model(name))
    widest = max(
        Grasp.from_corners(c).w_px for s in read_cornell(cornell_sample).samples for c in s.positives
    )
    assert ckpt.trained_with.widest_positive_px == pytest.approx(widest, abs=0.05)
    ranking, maps = ckpt.ranking(RankingConfig()), ckpt.belief_maps()
    scale = maps.map_px / maps.crop_px
    centre = maps.map_px / 2
    for width, refused in ((widest, False), (1.5 * widest, True)):
        grasp = Grasp(centre, centre, 0.3, 20 * scale, width * scale)
        got = decode_map(render_map_grasp(grasp, maps), Affine.identity(), ranking)
        assert (got.reason is NoGrasp.TOO_WIDE) is refused, (width, got.reason)
        if not refused:
            assert got.grasp is not None and got.grasp.w_px == pytest.approx(width * scale, rel=0.05)


def _top1(sample: Path, model: str, tmp_path: Path) -> float:
    out = tmp_path / f"{model}.json"
    result = CliRunner().invoke(
        cli, ["evaluate", str(sample), "--model", model, "--whole", "--device", "cpu", "--json", str(out)]
    )
    assert result.exit_code == 0, result.output
    return float(json.loads(out.read_text())["mean"]["top1"])


@pytest.mark.parametrize("name", REAL)
def test_it_beats_the_demo_model_on_real_images(cornell_sample: Path, tmp_path: Path, name: str) -> None:
    # These are its training images: a check that the shipped file works end to end, not a measure of
    # generalisation (docs/real-model.md has the nested cross-validation).
    real, demo = _top1(cornell_sample, name, tmp_path), _top1(cornell_sample, "demo", tmp_path)
    assert real >= 0.5 and real > demo


@pytest.mark.parametrize("name", REAL)
def test_it_carries_an_int8_network_beside_it(tmp_path: Path, name: str) -> None:
    """Each real-image model's int8 network is in a file of its own (1.4 MB), calibrated on its own
    training data, with its agreement with fp32 (0.94 and 0.82 single pass: under the 0.98 that lets
    --engine auto consider it, and the reason says so); --precision int8 runs it."""
    import torch

    from graspbag.model import precision
    from graspbag.model.autoengine import MIN_INT8_AGREEMENT, candidates
    from graspbag.model.checkpoint import int8_beside
    from graspbag.model.config import Precision
    from graspbag.model.inference import Engine

    path = resolve_model(name)
    side = int8_beside(path)
    assert side.is_file() and side.stat().st_size <= 4_000_000
    ckpt = load_checkpoint(path)
    record = ckpt.provenance["int8"]
    assert ckpt.int8_openvino is not None and record["file"] == side.name
    assert record["calibration_images"] >= 50 and record["top1_on_calibration"]["images"] >= 50
    # with test-time views, how often the run's answer is fp32's is measured with them too
    measured = record["top1_on_calibration"]
    assert ("agreement" in measured) == (measured["tta"] == ckpt.trained_with.tta > 1), measured
    assert record["calibration"] == "cornell-sample"  # a name: no path of the machine that made it
    if not precision.cpu_int8().ok:
        pytest.skip(f"needs int8: {precision.cpu_int8().reason}")
    found, skipped = candidates(ckpt, torch.device("cpu"), None)  # auto's own choice of precision
    usable = record["agreement"] >= MIN_INT8_AGREEMENT
    assert usable == ((Engine.OPENVINO, Precision.INT8) in found), skipped
    if not usable:
        assert f"agrees with fp32 on {record['agreement']:.2f}" in skipped["openvino int8"]
    # named, it runs whatever it agreed on
    assert (Engine.OPENVINO, Precision.INT8) in candidates(ckpt, torch.device("cpu"), Precision.INT8)[0]
    px = ckpt.config.input_px
    x = torch.randint(0, 256, (2, 3, px, px), dtype=torch.uint8)
    with torch.no_grad():  # it runs (its quality against fp32 is the agreement measured at export)
        q, f = ckpt.build_for(Precision.INT8)(x), ckpt.build()(x).maps
    assert q.shape == f.shape and bool(torch.isfinite(q).all())
