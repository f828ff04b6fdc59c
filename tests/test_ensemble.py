"""The rotation ensemble in the run path: ``graspbag run --tta N`` puts a frame's N transformed copies
through the network in one batch, maps them back exactly as ``evaluate`` does and ranks the M x N
hypotheses together; a model carries the inference it was measured with; the consensus score."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from graspbag.io.outputs import HYPOTHESES, records, run_metadata
from graspbag.model.inference import TTA_TRANSFORMS
from tests.helpers import FIXTURES, graspbag_run, invoke, viewer

FIXTURE = FIXTURES / "foxglove_protobuf.mcap"
HEADS = 3  #: the tiny model's M


def _frames(path: Path) -> list[dict[str, Any]]:
    return [r for _, _, r in records(path, HYPOTHESES)]


def test_run_ranks_every_views_hypotheses_together(tmp_path: Path, tiny_model: Path) -> None:
    out = tmp_path / "tta.mcap"
    result, summary = graspbag_run(FIXTURE, out, tiny_model, "--tta", "4")
    assert result.exit_code == 0, result.output
    assert "4 test-time transforms per frame, ranked together" in result.output
    frames = _frames(out)
    assert len(frames) == summary["frames_in"] == summary["frames_ok"] == 12 and summary["tta"] == 4
    for f in frames:
        hyps = f["hypotheses"]
        assert [h["rank"] for h in hyps] == list(range(4 * HEADS))
        assert sorted((h["transform"], h["head"]) for h in hyps) == sorted(
            (t, k) for t in TTA_TRANSFORMS[:4] for k in range(HEADS)
        )
        for h in hyps:
            assert h["index"] == TTA_TRANSFORMS.index(h["transform"]) * HEADS + h["head"]
    inference = json.loads(run_metadata(out)["graspbag.run"]["inference"])
    assert inference == {
        "tta": 4,
        "transforms": list(TTA_TRANSFORMS[:4]),
        "pooling": "the M x N mapped-back hypotheses ranked together",
        "from": "the command line",
    }
    # at four views a frame a pass takes 4 frames (16 inputs), not 8: the CPU's default bounds inputs
    assert run_metadata(out)["graspbag.run"]["batch_size"] == "4"
    viewer(out)  # every channel decodes as the viewer decodes it, the new fields included


def test_the_cpus_default_batch_bounds_the_inputs_of_a_pass() -> None:
    """8 frames a pass, fewer at many views (16 inputs at most); CUDA keeps 32 frames."""
    import torch

    from graspbag.model.inference import CPU_INPUTS_PER_PASS, default_batch_size

    cpu = torch.device("cpu")
    assert [default_batch_size(cpu, v) for v in (1, 2, 3, 4, 5, 8)] == [8, 8, 5, 4, 3, 2]
    assert all(default_batch_size(cpu, v) * v <= CPU_INPUTS_PER_PASS for v in range(2, 9))
    assert default_batch_size(cpu) == 8 and default_batch_size(torch.device("cuda"), 8) == 32


def test_a_run_refits_frames_with_no_grasp_when_asked(tmp_path: Path, tiny_model: Path) -> None:
    plain, refit = tmp_path / "plain.mcap", tmp_path / "refit.mcap"
    graspbag_run(FIXTURE, plain, tiny_model)
    result, summary = graspbag_run(FIXTURE, refit, tiny_model, "--refit-no-grasp")
    assert result.exit_code == 0 and summary["frames_ok"] == 12, result.output
    assert summary["refit_no_grasp"] is True and "no grasp refitted" in result.output
    assert json.loads(run_metadata(refit)["graspbag.run"]["ranking"])["refit_no_grasp"] is True
    assert json.loads(run_metadata(plain)["graspbag.run"]["ranking"])["refit_no_grasp"] is False
    # a model that carries the refit runs with it unless told otherwise; a later export keeps it
    carries, again = tmp_path / "refit.pt", tmp_path / "again.pt"
    assert invoke("export", tiny_model, "-o", carries, "--refit-no-grasp").exit_code == 0
    assert invoke("export", carries, "-o", again, "--tta", "2").exit_code == 0
    rows = {"refit": carries, "again": again}
    for name, model in rows.items():
        own, off = tmp_path / f"{name}-own.mcap", tmp_path / f"{name}-off.mcap"
        graspbag_run(FIXTURE, own, model, "--tta", "1")
        graspbag_run(FIXTURE, off, model, "--tta", "1", "--no-refit-no-grasp")
        assert json.loads(run_metadata(own)["graspbag.run"]["ranking"])["refit_no_grasp"] is True, name
        assert json.loads(run_metadata(off)["graspbag.run"]["ranking"])["refit_no_grasp"] is False, name
    assert len(_frames(refit)) == 12  # every frame accounted for (test_ranking: what a refit changes)


def test_the_single_pass_writes_no_transform(tmp_path: Path, tiny_model: Path) -> None:
    out = tmp_path / "plain.mcap"
    result, summary = graspbag_run(FIXTURE, out, tiny_model, "--tta", "1")
    assert result.exit_code == 0 and summary["tta"] == 1
    for f in _frames(out):
        assert len(f["hypotheses"]) == HEADS
        assert not any("transform" in h or "head" in h for h in f["hypotheses"])
    assert json.loads(run_metadata(out)["graspbag.run"]["inference"])["transforms"] == ["identity"]


def test_run_gives_what_evaluate_ranks(tmp_path: Path, tiny_model: Path) -> None:
    """One frame a batch: the network sees exactly the views evaluate's ensemble makes of that image
    (decoded at full size, as evaluate decodes it), and the ranked hypotheses are the same, in image
    pixels."""
    import torch

    from graspbag.io.images import to_frame
    from graspbag.io.recordings import open_recording
    from graspbag.model.checkpoint import load_checkpoint
    from graspbag.model.inference import Predictor

    out = tmp_path / "tta.mcap"
    result, _ = graspbag_run(
        FIXTURE, out, tiny_model, "--tta", "3", "--batch-size", "1", "--precision", "fp32", "--full-decode"
    )
    assert result.exit_code == 0, result.output
    with open_recording(FIXTURE) as rec:
        message = next(iter(rec.messages(["/cam/compressed"])))
        image = to_frame(message, rec.deserialise(message)).rgb
    ckpt = load_checkpoint(tiny_model)
    predictor = Predictor(ckpt.build_for("fp32"), torch.device("cpu"), "fp32", ckpt.ranking(ckpt_ranking()))
    prepared, _, ranked = predictor.predict_augmented([image], ckpt.preprocess(), 3, pool=True)
    want = ranked.hypotheses(0, prepared[0].to_map.inverse())
    got = next(f for f in _frames(out) if f["source_topic"] == "/cam/compressed")["hypotheses"]
    assert [h["index"] for h in got] == [h.index for h in want]
    for g, w in zip(got, want, strict=True):
        assert g["valid"] == w.valid
        if w.grasp is not None:
            assert math.isclose(g["grasp"]["x_px"], w.grasp.x_px, abs_tol=1e-3)
            assert math.isclose(g["grasp"]["theta_rad"], w.grasp.theta_rad, abs_tol=1e-4)


def ckpt_ranking() -> Any:
    from graspbag.core.ranking import RankingConfig

    return RankingConfig()


def test_a_model_carries_the_inference_it_was_measured_with(tmp_path: Path, tiny_model: Path) -> None:
    ensemble = tmp_path / "ensemble.pt"
    assert invoke("export", tiny_model, "-o", ensemble, "--tta", "2").exit_code == 0
    out = tmp_path / "own.mcap"
    result, summary = graspbag_run(FIXTURE, out, ensemble)
    assert result.exit_code == 0 and summary["tta"] == 2
    assert all(len(f["hypotheses"]) == 2 * HEADS for f in _frames(out))
    assert json.loads(run_metadata(out)["graspbag.run"]["inference"])["from"] == "the model"
    plain = tmp_path / "plain.mcap"
    result, summary = graspbag_run(FIXTURE, plain, ensemble, "--tta", "1")
    assert result.exit_code == 0 and summary["tta"] == 1
    assert all(len(f["hypotheses"]) == HEADS for f in _frames(plain))


def test_the_shipped_real_image_model_lists_its_inference() -> None:
    result = invoke("models", "--json")
    rows = {r["name"]: r for r in json.loads(result.output)["models"]}
    # measured with the single pass (at 256 px it is as right as its ensemble at 128 px was): run uses it
    assert rows["cornell-sample"]["inference"]["tta"] == 1
    assert rows["demo"]["inference"]["tta"] == 1  # the synthetic fixtures' baselines are the single pass
    # trained in every pose, measured with four views ranked together (docs/real-model.md)
    assert rows["cornell-sample-x4"]["inference"]["tta"] == 4
    assert "inference:" in invoke("models").output


def test_the_views_outside_a_models_training_poses_are_named() -> None:
    from graspbag.model.inference import untrained_views

    assert untrained_views(180, True) == []  # every turn and the mirror: every view is a trained pose
    assert untrained_views(90, True) == ["half-turn", "flip"]  # a quarter either way, mirrored or not
    assert untrained_views(90, False) == ["mirror", "half-turn", "flip", "transpose", "anti-transpose"]
    assert untrained_views(60, False) == list(TTA_TRANSFORMS[1:])  # the default recipe: the plain crop only
    rows = {r["name"]: r for r in json.loads(invoke("models", "--json").output)["models"]}
    assert rows["cornell-sample-x4"]["poses"]["untrained_views"] == []  # its four views are trained poses
    poses = rows["cornell-sample"]["poses"]
    assert poses["untrained_views"] == untrained_views(poses["max_rotation_deg"], poses["flip"])
    untrained = poses["untrained_views"]
    said = (
        f"--tta views it never trained on: {', '.join(untrained)}" if untrained else "every --tta view is a"
    )
    assert said in invoke("models").output


def test_an_ensemble_output_compares_with_a_single_pass(tmp_path: Path, tiny_model: Path) -> None:
    plain, tta = tmp_path / "plain.mcap", tmp_path / "tta.mcap"
    assert graspbag_run(FIXTURE, plain, tiny_model, "--tta", "1")[0].exit_code == 0
    assert graspbag_run(FIXTURE, tta, tiny_model, "--tta", "2")[0].exit_code == 0
    report = tmp_path / "r.json"
    result = invoke("compare", plain, tta, "--json", report)
    assert result.exit_code == 0, result.output
    r = json.loads(report.read_text())
    assert r["overall"]["frames"]["paired"] == 12
    assert r["metadata_differences"]["tta.mcap"]["inference.tta"] == [1, 2]


@pytest.mark.parametrize("bad", ["0", "9"])
def test_tta_outside_the_transforms_is_a_usage_error(tmp_path: Path, tiny_model: Path, bad: str) -> None:
    result, _ = graspbag_run(FIXTURE, tmp_path / "o.mcap", tiny_model, "--tta", bad)
    assert result.exit_code == 2 and "--tta" in result.output
    assert not (tmp_path / "o.mcap").exists()


def test_bench_pipeline_times_the_ensemble(tiny_model: Path) -> None:
    result = invoke(
        "bench", "pipeline", "--model", tiny_model, "--frames", "8", "--repeats", "1", "--io-threads", "1",
        "--tta", "2", "--device", "cpu", "--precision", "fp32", "--json",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    r = json.loads(result.output.splitlines()[-1])
    assert r["tta"] == 2 and r["pipeline_fps"] > 0 and r["model_fps"] > 0


# --- the consensus score -------------------------------------------------------------------------------


def test_consensus_is_the_mean_misfit_of_those_that_agree() -> None:
    from graspbag.core.consensus import NOT_A_CANDIDATE, consensus_scores

    g = np.array(
        [
            [
                [10.0, 10.0, 0.0, 4.0, 8.0],  # alone
                [40.0, 40.0, 0.1, 4.0, 8.0],  # b and c: the same grasp twice
                [40.5, 40.0, 0.05, 4.0, 8.0],
                [40.0, 40.0, 1.4, 4.0, 8.0],  # where b is, but turned: no agreement
                [0.0, 0.0, 0.0, 0.0, 0.0],  # invalid
            ]
        ]
    )
    valid = np.array([[True, True, True, True, False]])
    template = np.array([[0.2, 0.3, 0.1, 0.25, 0.0]])
    s = consensus_scores(g, valid, template, candidates=10)[0]
    assert s[0] == pytest.approx(0.2) and s[3] == pytest.approx(0.25)
    assert s[1] == pytest.approx(0.2) and s[2] == pytest.approx(0.2) and s[4] == math.inf
    few = consensus_scores(g, valid, template, candidates=2)[0]  # c (0.1) and a (0.2) are scored
    assert few[2] == pytest.approx(0.2) and few[0] == pytest.approx(0.2)
    assert few[1] == pytest.approx(0.3 + NOT_A_CANDIDATE) and few[3] == pytest.approx(0.25 + NOT_A_CANDIDATE)


def test_consensus_ranks_through_rank_maps() -> None:
    from graspbag.core.beliefmaps import BeliefMapConfig, render_map_grasp
    from graspbag.core.grasp import Grasp
    from graspbag.core.ranking import RankingConfig, Score, rank_maps, score_values

    cfg = BeliefMapConfig(map_px=64, crop_px=64)
    grasps = [Grasp(20, 20, 0.0, 6, 14), Grasp(44, 44, 0.0, 6, 14), Grasp(44.5, 44, 0.0, 6, 14)]
    maps = np.stack([render_map_grasp(g, cfg) for g in grasps])[None].astype(np.float32)
    import cv2

    # The lone grasp a little blurred, one of the agreeing pair much more: by misfit alone the sharp one
    # of the pair wins; with consensus it shares its partner's misfit and the lone grasp wins.
    maps[0, 0] = cv2.GaussianBlur(maps[0, 0], (3, 3), 0)
    maps[0, 1] = cv2.GaussianBlur(maps[0, 1], (7, 7), 0)
    plain = rank_maps(maps, RankingConfig())
    agreed = rank_maps(maps, RankingConfig(score=Score.CONSENSUS))
    assert np.all(plain.valid) and plain.iterations > 0
    # The fits do not depend on the score; the order is the consensus scores' of those fits.
    np.testing.assert_array_equal(plain.template, agreed.template)
    want = score_values(Score.CONSENSUS, plain, RankingConfig())
    assert agreed.order[0].tolist() == np.argsort(want[0], kind="stable").tolist()
    assert plain.order[0, 0] == 2 and agreed.order[0, 0] == 0  # the score changed the order


@pytest.mark.parametrize(
    ("width", "height", "roi"), [(640, 480, None), (641, 479, None), (640, 480, (10, 20, 301))]
)
def test_maps_come_back_through_a_copy_that_equals_the_resampling(
    width: int, height: int, roi: tuple[int, int, int] | None
) -> None:
    """The transforms are the square's symmetries, so a view's maps come back by a transpose and
    reversals, not bilinear resampling: the same values bit for bit as cv2.warpAffine gives; a transform
    that is not one (a small turn) is still resampled."""
    import cv2

    from graspbag.core.transforms import Affine
    from graspbag.datasets.preprocess import PreprocessConfig
    from graspbag.model.inference import _square_symmetry, map_back, tta_views

    pre = PreprocessConfig(crop_px=320, input_px=128, map_px=64)
    maps = np.random.default_rng(0).random((3, 64, 64), dtype=np.float32)
    views = tta_views(pre, width, height, len(TTA_TRANSFORMS), roi)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    for view in views[1:]:
        into = views[0].to_map.inverse().then(view.to_map)
        assert _square_symmetry(into, 64) is not None, view.name
        want = np.stack(
            [cv2.warpAffine(m, into.matrix, (64, 64), flags=flags, borderValue=0.0) for m in maps]
        )
        assert np.array_equal(map_back(maps, views[0].to_map, view.to_map, 64), want), view.name
    turned = views[0].to_map.then(Affine.similarity(angle_rad=0.1, centre=(31.5, 31.5)))
    assert _square_symmetry(views[0].to_map.inverse().then(turned), 64) is None
    into = views[0].to_map.inverse().then(turned)
    want = np.stack([cv2.warpAffine(m, into.matrix, (64, 64), flags=flags, borderValue=0.0) for m in maps])
    assert np.array_equal(map_back(maps, views[0].to_map, turned, 64), want)


def test_a_batchs_views_pool_into_one_array_as_each_image_pools_alone() -> None:
    """The writer's and evaluate's pooling of a batch (:meth:`Predictor.pool_batch`: every view
    written once into the batch's array) is each image's :func:`pool_views`, transform-major; a single
    view is the maps as they came."""
    import torch

    from graspbag.datasets.preprocess import PreprocessConfig
    from graspbag.model.inference import Predictor, pool_views, tta_views

    pre = PreprocessConfig(crop_px=320, input_px=128, map_px=64)
    rng = np.random.default_rng(1)
    predictor = Predictor(torch.nn.Identity(), torch.device("cpu"))
    for n in (1, 2, len(TTA_TRANSFORMS)):
        maps = rng.random((3, n, 5, 64, 64), dtype=np.float32)
        views = [tta_views(pre, 640 + i, 480, n) for i in range(3)]
        pooled = predictor.pool_batch(maps, views, 64)
        assert pooled.shape == (3, 5 * n, 64, 64)
        for i in range(3):
            assert np.array_equal(pooled[i], pool_views(maps[i], views[i], 64))
            assert np.array_equal(pooled[i, :5], maps[i, 0])  # the plain view first, as it came


@pytest.mark.parametrize(
    ("width", "height", "crop", "roi"),
    [(640, 480, 350, None), (641, 479, 300, None), (320, 240, 351, None), (640, 480, 300, (10, 20, 301))],
)
def test_a_views_pixels_are_the_plain_crops_moved(
    width: int, height: int, crop: int, roi: tuple[int, int, int] | None
) -> None:
    """Each view's network input is the plain crop's pixels moved by the view's symmetry, not a second
    resampling of the image: what cv2.warpAffine of the view's own transform gives, bit for bit for the
    mirrors and the half turn (the x4 ensemble), within one grey level on under 1 % of pixels for the
    quarter turns; a transform that is not a symmetry of the crop is resampled from the image."""
    from graspbag.core.transforms import Affine
    from graspbag.datasets.preprocess import PreprocessConfig, warp_image
    from graspbag.model.inference import View, tta_views, view_pixels

    pre = PreprocessConfig(crop_px=crop, input_px=128, map_px=64)
    image = np.random.default_rng(1).integers(0, 256, (height, width, 3), dtype=np.uint8)
    views = tta_views(pre, width, height, len(TTA_TRANSFORMS), roi)
    turn = Affine.similarity(angle_rad=0.3, centre=(width / 2, height / 2))
    views.append(View("turn", turn.then(views[0].to_input), views[0].to_map))
    got = view_pixels(image, views, 128)
    for view, pixels in zip(views, got, strict=True):
        want = warp_image(image, view.to_input, 128).transpose(2, 0, 1)
        if view.name in ("identity", "mirror", "half-turn", "flip", "turn"):
            assert np.array_equal(pixels, want), view.name
        else:
            diff = np.abs(pixels.astype(np.int16) - want)
            assert diff.max() <= 1 and (diff > 0).mean() < 0.01, view.name
