"""Other people's grasp detectors: ONNX networks of the GG-CNN / GR-ConvNet convention decoded, run,
evaluated and compared like graspbag's own; depth paired with colour by stamp. The networks here are
real ones: a small GG-CNN-style network trained on graspbag's synthetic data and exported to ONNX, as a
third-party model would reach a user."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from graspbag.core.grasp import Grasp, angle_difference
from graspbag.core.qualitymaps import PeakDecode, decode_quality_maps, local_peaks
from graspbag.core.ranking import NoGrasp
from graspbag.datasets.synth import SynthConfig, generate
from graspbag.errors import CheckpointError
from graspbag.io.outputs import HYPOTHESES, records
from graspbag.model.ggcnn import QualityTrainConfig, targets, train_and_export
from graspbag.model.graspmaps import Channels
from tests.helpers import graspbag_run, invoke, viewer

pytest.importorskip("onnxruntime")


def _bump(side: int, x: float, y: float, height: float, sigma: float = 3.0) -> np.ndarray:
    yy, xx = np.mgrid[:side, :side]
    bump: np.ndarray = height * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma**2))
    return bump


def test_peaks_strongest_first_spaced_off_the_border_and_above_the_threshold() -> None:
    side = 96
    bumps = [
        (30, 40, 0.9),
        (37, 42, 0.8),
        (70, 60, 0.6),
        (50, 75, 0.7),
    ]  # the second: within 10 px of the first
    bumps += [(50, 20, 0.15), (3, 50, 1.0)]  # below the threshold; at the border
    q = np.sum([_bump(side, x, y, v, sigma=1.5) for x, y, v in bumps], axis=0).astype(np.float32)
    config = PeakDecode(peaks=5, min_distance_px=10, quality_sigma_px=0)
    assert local_peaks(q, config) == [(40, 30), (75, 50), (60, 70)]
    assert local_peaks(q, PeakDecode(peaks=2, min_distance_px=10, quality_sigma_px=0)) == [(40, 30), (75, 50)]
    assert local_peaks(q, PeakDecode(peaks=5, min_distance_px=4, quality_sigma_px=0))[:2] == [
        (40, 30),
        (42, 37),
    ]


def test_decode_reads_angle_and_opening_in_the_projects_convention() -> None:
    """θ counter-clockwise with y up (theirs) is theta_rad = -θ (graspbag's, y down); the opening is
    the width map times the scale, the plate half of it; a frame short of peaks fills with no grasp."""
    side, theta_theirs, width = 96, math.radians(30), 0.4
    maps = np.zeros((1, 4, side, side), np.float32)
    maps[0, 0] = _bump(side, 48, 50, 0.9)
    maps[0, 1], maps[0, 2], maps[0, 3] = math.cos(2 * theta_theirs), math.sin(2 * theta_theirs), width
    result = decode_quality_maps(maps, PeakDecode(peaks=3, width_scale_px=150.0))
    assert result.reason[0].tolist() == [NoGrasp.VALID, NoGrasp.EMPTY, NoGrasp.EMPTY]
    x, y, theta, h, w = result.grasp_map[0, 0].tolist()
    assert (x, y) == (48, 50)
    assert theta == pytest.approx(-theta_theirs, abs=1e-5)
    assert w == pytest.approx(60.0, rel=1e-4) and h == pytest.approx(30.0, rel=1e-4)
    assert result.peak[0, 0] == pytest.approx(float(result.peak.max()))
    assert result.order[0].tolist() == [0, 1, 2] and math.isnan(float(result.template[0, 0]))


@pytest.mark.parametrize("theta_deg", [-80.0, -30.0, 0.0, 45.0, 89.0])
def test_targets_decode_back_to_their_grasp(theta_deg: float) -> None:
    """decode(encode(x)) ≈ x: the training targets of one grasp decode to that grasp."""
    g = Grasp(64.0, 60.0, math.radians(theta_deg), 20.0, 40.0)
    maps = targets([g], 128, 64.0)[None]
    got = decode_quality_maps(maps, PeakDecode(peaks=1, min_distance_px=9, width_scale_px=64.0)).grasp_map[
        0, 0
    ]
    assert abs(got[0] - g.x_px) <= 3 and abs(got[1] - g.y_px) <= 3
    assert math.degrees(angle_difference(float(got[2]), g.theta_rad)) < 3
    assert got[4] == pytest.approx(g.w_px, rel=0.05)


@pytest.mark.parametrize("theta_deg", [-70.0, 0.0, 25.0, 90.0])
def test_test_time_views_average_into_the_plain_crops_maps(theta_deg: float) -> None:
    """One grasp seen through each of the eight test-time views (its targets drawn in each view's map,
    as an equivariant network would output them) pools back into the plain crop: the same centre, angle
    and opening; the angle pairs' signs follow each symmetry."""
    from graspbag.datasets.preprocess import PreprocessConfig
    from graspbag.model.graspmaps import doubled_angle_map, pool_quality_views
    from graspbag.model.inference import tta_views

    views = tta_views(PreprocessConfig(crop_px=350, input_px=128, map_px=128), 640, 480, 8)
    plain = views[0].to_map
    g = Grasp(70.0, 52.0, math.radians(theta_deg), 20.0, 40.0)
    seen = np.stack([targets([plain.inverse().then(v.to_map).apply_grasp(g)], 128, 64.0) for v in views])
    pooled = pool_quality_views(seen, views, 128)
    config = PeakDecode(peaks=1, min_distance_px=9, width_scale_px=64.0)
    want = decode_quality_maps(targets([g], 128, 64.0)[None], config).grasp_map[0, 0]
    got = decode_quality_maps(pooled[None], config).grasp_map[0, 0]
    assert got[:2].tolist() == want[:2].tolist()
    assert math.degrees(angle_difference(float(got[2]), g.theta_rad)) < 3
    assert got[4] == pytest.approx(float(want[4]), rel=1e-5)
    signs = {
        v.name: np.diag(doubled_angle_map(plain.inverse().then(v.to_map))).round(9).tolist() for v in views
    }
    assert signs == {
        "identity": [1, 1], "mirror": [1, -1], "half-turn": [1, 1], "flip": [1, -1],
        "quarter-turn": [-1, -1], "three-quarter-turn": [-1, -1], "transpose": [-1, 1], "anti-transpose": [-1, 1],
    }  # fmt: skip
    assert np.array_equal(pool_quality_views(seen[:1], views[:1], 128), seen[0])


# --- real networks ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def synth_with_depth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Synthetic Cornell-format scenes with a depth image each (pcdNNNNd.tiff: a table at 0.70 m, the
    objects 4 cm above it, a few holes), as many Cornell copies carry them."""
    out = tmp_path_factory.mktemp("qm") / "synth"
    generate(out, SynthConfig(objects_per_class=1, views=2, seed=11, scene="cornell"))
    for png in sorted(out.rglob("pcd*r.png")):
        read = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
        assert read is not None
        grey = read.astype(np.float32)
        depth = np.where(grey < np.median(grey) - 25, 0.66, 0.70).astype(np.float32)
        depth[::37, ::41] = 0.0  # holes: no return
        cv2.imwrite(str(png.with_name(png.name.replace("r.png", "d.tiff"))), depth)
    return out


@pytest.fixture(scope="module")
def models(synth_with_depth: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """An RGB and an RGB-D GG-CNN-style network trained for a few epochs (seconds), as ONNX; declared
    with a low peak threshold (metadata ``graspbag.threshold``), as so short a training leaves the
    quality maps low, so that every frame has hypotheses to score."""
    from graspbag.datasets.cornell import read_cornell

    samples = read_cornell(synth_with_depth).samples
    out = tmp_path_factory.mktemp("onnx")
    paths = {}
    for channels in ("rgb", "rgbd"):
        config = QualityTrainConfig(
            input_px=64, crop_px=300, channels=Channels(channels), epochs=12, width=8, lr=3e-3
        )
        paths[channels] = out / f"ggcnn-{channels}.onnx"
        train_and_export(samples, paths[channels], config, {"threshold": "0.01"})
    return paths


@pytest.fixture(scope="module")
def converted(synth_with_depth: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("converted") / "synth.mcap"
    result = invoke("convert", "cornell", synth_with_depth, "-o", out)
    assert result.exit_code == 0, result.output
    assert "depth: " in result.output
    return out


def test_the_exported_network_is_recognised_by_its_output_names(models: dict[str, Path]) -> None:
    result = invoke("declare", models["rgbd"], "--show")
    assert result.exit_code == 0, result.output
    assert "recognised from the output names" in result.output
    assert "rgbd, 64 px, cropped 300 px" in result.output


def test_positional_outputs_are_refused_until_declared(models: dict[str, Path], tmp_path: Path) -> None:
    import onnx

    from graspbag.model.checkpoint import load_model

    model = onnx.load(str(models["rgb"]))
    for i, out in enumerate(model.graph.output):
        old, out.name = out.name, f"output_{i}"
        for node in model.graph.node:
            node.output[:] = [f"output_{i}" if o == old else o for o in node.output]
    anonymous = tmp_path / "anonymous.onnx"
    anonymous.write_bytes(model.SerializeToString())
    with pytest.raises(
        CheckpointError, match=r"outputs \['output_0'.*not the GG-CNN / GR-ConvNet convention.*declare"
    ):
        load_model(anonymous)
    declared = tmp_path / "declared.onnx"
    result = invoke("declare", anonymous, "-o", declared, "--outputs", "ggcnn", "--threshold", "0.3")
    assert result.exit_code == 0, result.output
    contract = load_model(declared).contract
    assert contract.outputs == ("output_0", "output_1", "output_2", "output_3")
    assert contract.decode.threshold == 0.3 and "declared" in contract.how
    refused = invoke(
        "declare", anonymous, "-o", tmp_path / "x.onnx", "--outputs", "quality=nope,cos=a,sin=b,width=c"
    )
    assert refused.exit_code == 1 and "with the file's output names" in refused.output


def test_a_file_that_is_not_onnx_is_refused_by_name(tmp_path: Path) -> None:
    from graspbag.model.checkpoint import load_model

    bad = tmp_path / "broken.onnx"
    bad.write_bytes(b"\x08\x07garbage")
    with pytest.raises(CheckpointError, match=r"broken\.onnx"):
        load_model(bad)


def test_run_evaluate_and_every_onnx_engine_agree(
    models: dict[str, Path], converted: Path, tmp_path: Path
) -> None:
    """The RGB network over a labelled recording: run scores each frame as evaluate does; OpenVINO gives
    onnxruntime's grasps; the output decodes in the viewer; compare pairs it with a graspbag run."""
    runs = {}
    for engine in ("onnxruntime", "openvino"):
        if engine == "openvino":
            pytest.importorskip("openvino")
        out = tmp_path / f"{engine}.mcap"
        result, summary = graspbag_run(converted, out, models["rgb"], "--engine", engine, "--hypotheses", "4")
        assert result.exit_code == 0, result.output
        assert summary["frames_ok"] == summary["frames_in"] > 0
        runs[engine] = (out, summary)
    first, second = ([r["hypotheses"] for _, _, r in records(p, HYPOTHESES)] for p, _ in runs.values())
    assert all(len(h) == 4 for h in first)
    assert sum(h["valid"] for frame in first for h in frame) >= len(first)  # grasps to score, not none
    for a, b in zip(first, second, strict=True):
        for ha, hb in zip(a, b, strict=True):
            assert ha["valid"] == hb["valid"]
            if ha["valid"]:
                assert abs(ha["grasp"]["x_px"] - hb["grasp"]["x_px"]) < 0.5 and "template" not in ha
    out, summary = runs["onnxruntime"]
    meta = json.loads(_metadata(out)["model"])
    assert meta["family"] == "quality-maps" and meta["contract"]["outputs"]["quality"] == "pos_output"
    report = tmp_path / "eval.json"
    evaluated = invoke("evaluate", converted, "--model", models["rgb"], "--hypotheses", "4", "--json", report)
    assert evaluated.exit_code == 0, evaluated.output
    assert "every image is a test image" in evaluated.output
    fold = json.loads(report.read_text())["folds"][0]
    acc = summary["accuracy"]
    assert fold["images"] == acc["labelled_frames"]
    assert (acc["top1"], acc["lower"], acc["upper"]) == (
        round(fold["top1"], 4),
        round(fold["lower"], 4),
        round(fold["upper"], 4),
    )
    for r in viewer(out):
        assert r["undecodable"] == 0 and r["refused"] == {} and r["annotations"] > 0, r
    assert any(
        t.startswith("#0 p0 quality 0.") for t in _captions(out)
    )  # a peak's quality, not "h0 misfit nan"
    assert invoke("preview", out, "-o", tmp_path / "sheet.png", "--limit", "4").exit_code == 0
    ours = tmp_path / "ours.mcap"
    assert graspbag_run(converted, ours, "demo", "--precision", "fp32")[0].exit_code == 0
    compared = invoke("compare", ours, out, "--json", tmp_path / "compare.json")
    assert compared.exit_code == 0, compared.output
    overall = json.loads((tmp_path / "compare.json").read_text())["overall"]
    assert overall["frames"]["paired"] == summary["frames_in"] and overall["frames"]["only_in_new"] == 0


def _captions(path: Path) -> list[str]:
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
    from mcap.reader import make_reader

    with path.open("rb") as f:
        return [
            t.text
            for _, channel, m in make_reader(f).iter_messages()
            if channel.topic.endswith("/annotations")
            for t in ImageAnnotations.FromString(m.data).texts
        ]


def _metadata(path: Path) -> dict[str, str]:
    from mcap.reader import make_reader

    with path.open("rb") as f:
        for m in make_reader(f).iter_metadata():
            if m.name == "graspbag.run":
                return dict(m.metadata)
    raise AssertionError("no graspbag.run metadata")


def test_an_rgbd_model_pairs_depth_by_stamp_as_evaluate_reads_it(
    models: dict[str, Path], converted: Path, tmp_path: Path
) -> None:
    """The converted set carries /cornell/depth; a run pairs it with every frame and scores the frames
    as evaluate does from the directory's depth TIFFs (holes filled the same way)."""
    out = tmp_path / "rgbd.mcap"
    result, summary = graspbag_run(converted, out, models["rgbd"], "--depth-topic", "/cornell/depth")
    assert result.exit_code == 0, result.output
    n = summary["frames_in"]
    assert summary["depth"]["frames_paired"] == n and summary["depth"]["frames_unpaired"] == 0
    assert summary["per_topic"]["/cornell/image"]["no_grasp"] < n  # the depth reached the network
    assert list(summary["per_topic"]) == ["/cornell/image"]  # the depth topic is not a colour input
    report = tmp_path / "eval.json"
    assert invoke("evaluate", converted, "--model", models["rgbd"], "--json", report).exit_code == 0
    fold = json.loads(report.read_text())["folds"][0]
    assert summary["accuracy"]["upper"] == round(fold["upper"], 4)
    assert summary["accuracy"]["top1"] == round(fold["top1"], 4)
    missing = graspbag_run(converted, tmp_path / "x.mcap", models["rgbd"])[0]
    assert (
        missing.exit_code == 1
        and "sees rgbd: name the recording's depth image topic with --depth-topic" in missing.output
    )
    wrong = graspbag_run(converted, tmp_path / "y.mcap", models["rgb"], "--depth-topic", "/cornell/depth")[0]
    assert wrong.exit_code == 1 and "sees rgb; it takes no depth image" in wrong.output


@pytest.mark.parametrize(("kind", "tta"), [("rgb", 4), ("rgbd", 2)])
def test_test_time_views_run_as_evaluate_scores_them(
    models: dict[str, Path], converted: Path, tmp_path: Path, kind: str, tta: int
) -> None:
    """``--tta N`` for a quality-map model (the views' maps averaged): a run scores each labelled frame
    as evaluate does (depth through every view for RGB-D), records the inference, and its grasps are
    not the single pass's."""
    depth = ["--depth-topic", "/cornell/depth"] if kind == "rgbd" else []
    out = tmp_path / "tta.mcap"
    result, summary = graspbag_run(converted, out, models[kind], "--tta", str(tta), *depth)
    assert result.exit_code == 0, result.output
    assert summary["tta"] == tta and summary["frames_ok"] == summary["frames_in"] > 0
    report = tmp_path / "eval.json"
    evaluated = invoke("evaluate", converted, "--model", models[kind], "--tta", str(tta), "--json", report)
    assert evaluated.exit_code == 0, evaluated.output
    assert f"{tta} test-time transforms" in evaluated.output
    fold, acc = json.loads(report.read_text())["folds"][0], summary["accuracy"]
    assert (acc["top1"], acc["upper"]) == (round(fold["top1"], 4), round(fold["upper"], 4))
    plain = tmp_path / "plain.mcap"
    assert graspbag_run(converted, plain, models[kind], *depth)[0].exit_code == 0
    pooled, single = ([r["hypotheses"] for _, _, r in records(p, HYPOTHESES)] for p in (out, plain))
    assert len(pooled) == len(single) and pooled != single
    assert not any("transform" in h for frame in pooled for h in frame)  # one averaged map's peaks


def _depth_recording(path: Path, skip_depth_of: int, offset_ns: int) -> int:
    """Six colour frames (foxglove.RawImage rgb8) and a 16UC1 depth image (millimetres) ``offset_ns``
    after each but one; the number of colour frames."""
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    from graspbag.io.annotate import timestamp
    from graspbag.io.mcapwriter import McapOutput

    t0, period, frames = 1_700_000_000 * 10**9, 100_000_000, 6
    rng = np.random.default_rng(3)

    def raw(stamp: int, encoding: str, step: int, data: bytes) -> RawImage:
        return RawImage(
            timestamp=timestamp(stamp),
            frame_id="cam",
            width=160,
            height=120,
            encoding=encoding,
            step=step,
            data=data,
        )

    with McapOutput(path) as mcap:
        colour = mcap.protobuf_channel("/camera/color", RawImage)
        depth = mcap.protobuf_channel("/camera/depth", RawImage)
        for i in range(frames):
            t = t0 + i * period
            rgb = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
            mcap.write_proto(colour, t, raw(t, "rgb8", 480, rgb.tobytes()))
            if i != skip_depth_of:
                mm = np.full((120, 160), 700, np.uint16)
                mm[40:80, 60:100] = 650
                mm[::9, ::13] = 0
                mcap.write_proto(depth, t + offset_ns, raw(t + offset_ns, "16UC1", 320, mm.tobytes()))
    return frames


def test_a_frame_without_depth_is_an_error_record_never_dropped(
    models: dict[str, Path], tmp_path: Path
) -> None:
    rec = tmp_path / "rgbd.mcap"
    frames = _depth_recording(rec, skip_depth_of=2, offset_ns=8_000_000)
    out = tmp_path / "out.mcap"
    result, summary = graspbag_run(
        rec, out, models["rgbd"], "--depth-topic", "/camera/depth", "--depth-tolerance", "10"
    )
    assert result.exit_code == 3, result.output  # finished, one frame an error record
    assert summary["frames_in"] == frames and summary["frames_ok"] == frames - 1
    assert summary["depth"] == {
        "topic": "/camera/depth",
        "tolerance_ms": 10.0,
        "messages": frames - 1,
        "frames_paired": frames - 1,
        "frames_unpaired": 1,
    }
    assert any(
        "no depth image on /camera/depth within 10 ms" in e and "92.0 ms away" in e for e in summary["errors"]
    )
    alone = graspbag_run(
        rec,
        tmp_path / "alone.mcap",
        models["rgbd"],
        "--topic",
        "/camera/depth",
        "--depth-topic",
        "/camera/depth",
    )[0]
    assert (
        alone.exit_code == 1
        and "is the only image topic chosen: name the colour camera's topic" in alone.output
    )
    tight = graspbag_run(
        rec,
        tmp_path / "tight.mcap",
        models["rgbd"],
        "--depth-topic",
        "/camera/depth",
        "--depth-tolerance",
        "5",
    )[1]
    assert tight["frames_ok"] == 0 and tight["depth"]["frames_unpaired"] == frames


def test_depth_decodes_in_metres_from_every_encoding() -> None:
    from graspbag.io.images import ImageFields, decode_depth

    mm = np.array([[0, 650], [700, 1000]], np.uint16)
    got = decode_depth(ImageFields(0, "", False, mm.byteswap().tobytes(), 2, 2, "16UC1", 4, True))
    assert np.allclose(got, [[0.0, 0.65], [0.7, 1.0]]) and got.dtype == np.float32
    metres = np.array([[np.nan, 0.5], [-1.0, 2.0]], "<f4")
    got = decode_depth(ImageFields(0, "", False, metres.tobytes(), 2, 2, "32FC1", 8))
    assert got.tolist() == [[0.0, 0.5], [0.0, 2.0]]  # no return, whatever the sensor wrote: 0
    from graspbag.io.images import FrameError

    with pytest.raises(FrameError, match="supported: 16UC1, mono16, 32FC1"):
        decode_depth(ImageFields(0, "", False, b"\0" * 4, 2, 2, "8UC1", 2))


def test_a_point_cloud_becomes_a_depth_image_as_ggcnn_makes_it(tmp_path: Path) -> None:
    from graspbag.datasets.cornell import depth_from_cloud

    text = "# .PCD v.7\nFIELDS x y z rgb index\nDATA ascii\n3 4 0 4.1e-39 5\n0 0 600 0 0\n1 2 2 0 99\n"
    depth = depth_from_cloud(text, (2, 4), "cloud")
    assert depth[1, 1] == pytest.approx(0.005) and depth[0, 0] == pytest.approx(0.6)
    assert (depth == 0).sum() == 6  # index 99 is outside the image: left out


def test_converted_depth_reads_back_as_written(synth_with_depth: Path, converted: Path) -> None:
    from graspbag.datasets.cornell import read_cornell
    from graspbag.datasets.cornell_mcap import load_dataset

    direct, back = read_cornell(synth_with_depth).samples, load_dataset(converted).samples
    assert len(direct) == len(back) > 0
    for a, b in zip(direct, back, strict=True):
        assert np.array_equal(a.read_depth(), b.read_depth())


def test_a_fleet_runs_the_onnx_model(models: dict[str, Path], converted: Path, tmp_path: Path) -> None:
    inputs = tmp_path / "in"
    inputs.mkdir()
    for name in ("a.mcap", "b.mcap"):
        (inputs / name).write_bytes(converted.read_bytes())
    result = invoke("run", inputs, "-o", tmp_path / "out", "--model", models["rgb"], "--device", "cpu")
    assert result.exit_code == 0, result.output
    fleet: dict[str, Any] = json.loads((tmp_path / "out" / "fleet.json").read_text())
    assert sorted(r["recording"] for r in fleet["recordings"]) == ["a", "b"]
    assert all(r["status"] == "ok" and r["frames_ok"] == r["frames_in"] > 0 for r in fleet["recordings"])
    assert all(r["accuracy"]["hypotheses"] == 5 * r["frames_in"] for r in fleet["recordings"])


def test_auto_measures_the_onnx_runtimes_once(
    models: dict[str, Path], converted: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An ONNX model's auto engine is the faster of onnxruntime and OpenVINO here, measured once and
    remembered; the torch engine the suite pins is not a candidate, and the choice says so."""
    pytest.importorskip("openvino")
    monkeypatch.setenv("GRASPBAG_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("GRASPBAG_ENGINE")
    summaries = [
        graspbag_run(
            converted, tmp_path / f"auto{i}.mcap", models["rgbd"], "--depth-topic", "/cornell/depth"
        )[1]
        for i in (0, 1)
    ]
    first, second = (s["engine_choice"] for s in summaries)
    assert set(first["ms_per_frame"]) == {"onnxruntime fp32", "openvino fp32"} and not first["from_cache"]
    assert "torch engines run graspbag's own networks only" in first["skipped"]["fused"]
    assert second["from_cache"] and second["engine"] == first["engine"]
    monkeypatch.setenv("GRASPBAG_ENGINE", "fused")  # a torch engine asked: the same choice, and why
    pinned = graspbag_run(converted, tmp_path / "pinned.mcap", models["rgb"])[1]["engine_choice"]
    assert pinned["why"].startswith("--engine fused runs graspbag's own networks only; for this ONNX model:")


def test_a_trained_network_is_read_back_for_fine_tuning(models: dict[str, Path]) -> None:
    """train-ggcnn --init: the ONNX's weights back in torch compute what onnxruntime computes; another
    shape is refused by name."""
    import onnxruntime as ort
    import torch

    from graspbag.model.ggcnn import load_onnx_weights

    config = QualityTrainConfig(input_px=64, channels=Channels.RGB, width=8)
    net = load_onnx_weights(models["rgb"], config).eval()
    x = np.random.default_rng(0).normal(size=(2, 3, 64, 64)).astype(np.float32)
    with torch.no_grad():
        ours = [o.numpy() for o in net(torch.from_numpy(x))]
    theirs = ort.InferenceSession(str(models["rgb"]), providers=["CPUExecutionProvider"]).run(None, {"x": x})
    for a, b in zip(ours, theirs, strict=True):
        assert np.allclose(a, b, atol=1e-5)
    with pytest.raises(CheckpointError, match=r"not a train-ggcnn network of this shape \(rgb, --width 16\)"):
        load_onnx_weights(models["rgb"], QualityTrainConfig(input_px=64, channels=Channels.RGB, width=16))


def test_an_int8_onnx_its_authors_quantised_runs_as_int8(
    models: dict[str, Path], converted: Path, tmp_path: Path
) -> None:
    """An ONNX quantised by its own tools (onnxruntime's static QDQ quantiser, calibrated on the data's
    crops) is recognised as int8 and runs in both runtimes; asking it for fp32 is refused with why, and
    graspbag does not pretend to quantise an fp32 one."""
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static

    from graspbag.datasets.cornell_mcap import load_dataset
    from graspbag.model.checkpoint import load_model
    from graspbag.model.ggcnn import _normalised, sample_input

    config = QualityTrainConfig(input_px=64, crop_px=300, channels=Channels.RGB, width=8)
    crops = [
        _normalised(sample_input(s, config, None)[0][None], Channels.RGB)
        for s in load_dataset(converted).samples[:8]
    ]

    class Crops(CalibrationDataReader):  # type: ignore[misc]
        def __init__(self) -> None:
            self.left = list(crops)

        def get_next(self) -> dict[str, np.ndarray] | None:
            return {"x": self.left.pop()} if self.left else None

    int8 = tmp_path / "ggcnn-int8.onnx"
    quantize_static(str(models["rgb"]), str(int8), Crops(), quant_format=QuantFormat.QDQ,
                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8)  # fmt: skip
    assert load_model(int8).contract.quantised and not load_model(models["rgb"]).contract.quantised
    for engine in ("onnxruntime", "openvino"):
        if engine == "openvino":
            pytest.importorskip("openvino")
        result, summary = graspbag_run(converted, tmp_path / f"{engine}.mcap", int8, "--engine", engine)
        assert result.exit_code == 0 and summary["precision"] == "int8", result.output
        assert summary["frames_ok"] == summary["frames_in"] > 0
    refused = graspbag_run(converted, tmp_path / "fp32.mcap", int8, "--precision", "fp32")[0]
    assert refused.exit_code == 1 and "runs at int8: it is a quantised (int8) graph" in refused.output
    pretend = graspbag_run(converted, tmp_path / "x.mcap", models["rgb"], "--precision", "int8")[0]
    assert pretend.exit_code != 0 and "graspbag does not quantise ONNX models" in pretend.output
