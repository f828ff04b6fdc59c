from __future__ import annotations

import hashlib
import json
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from click.testing import CliRunner
from graspbag.cli.main import cli

from graspbag.errors import RecordingError
from graspbag.io.images import (
    PIXEL_FORMATS,
    FrameError,
    ImageFields,
    decode_compressed,
    decode_pixels,
    to_frame,
)
from graspbag.io.recordings import Container, open_recording
from tests.helpers import FIXTURES, viewer

NAMES = ["ros1.bag", "ros2_sqlite3", "ros2_mcap", "foxglove_protobuf.mcap", "foxglove_json.mcap"]
CONTAINERS = [Container.ROS1, Container.ROS2, Container.ROS2, Container.MCAP, Container.MCAP]

sys.path.insert(0, str(FIXTURES))
import make_fixtures  # type: ignore[import-not-found]  # noqa: E402


def digest(path: Path) -> dict[str, str]:
    files = sorted(path.rglob("*")) if path.is_dir() else [path]
    return {
        str(f.relative_to(path.parent)): hashlib.sha256(f.read_bytes()).hexdigest()
        for f in files
        if f.is_file()
    }


def test_fixtures_regenerate_unchanged(tmp_path: Path) -> None:
    make_fixtures.make_all(tmp_path)
    for name in NAMES:
        assert digest(tmp_path / name) == digest(FIXTURES / name), name
        size = (
            sum(f.stat().st_size for f in (FIXTURES / name).rglob("*"))
            if (FIXTURES / name).is_dir()
            else (FIXTURES / name).stat().st_size
        )
        assert size < 500_000, f"{name} is {size} bytes: keep fixtures small"


@pytest.mark.parametrize(("name", "container"), list(zip(NAMES, CONTAINERS, strict=True)))
def test_every_fixture_reads_and_decodes(name: str, container: Container) -> None:
    with open_recording(FIXTURES / name) as rec:
        assert rec.container is container
        stats = {s.channel.topic: s for s in rec.topics()}
        images = [t for t, s in stats.items() if "Image" in s.channel.msgtype]
        assert len(images) == 2 and all(stats[t].count == make_fixtures.FRAMES for t in images)
        assert len(stats) == 3  # plus one topic that is not an image
        frames = [to_frame(m, rec.deserialise(m)) for m in rec.messages(images)]
        assert rec.stopped is None
    assert len(frames) == 2 * make_fixtures.FRAMES
    for f in frames:
        assert f.rgb.dtype == np.uint8 and f.rgb.ndim == 3 and f.rgb.shape[2] == 3
        assert f.rgb.std() > 5  # a real picture, not a blank
        assert f.frame_id in ("camera_optical", "cam")


def test_stamps_fall_back_and_normalise() -> None:
    with open_recording(FIXTURES / "ros1.bag") as rec:
        frames = [
            to_frame(m, rec.deserialise(m)) for m in rec.messages() if m.channel.msgtype.endswith("Image")
        ]
    raw = [f for f in frames if f.topic == "/camera/rgb/image_raw"]
    comp = [f for f in frames if f.topic.endswith("compressed")]
    expected = [make_fixtures.T0_NS + i * make_fixtures.PERIOD_NS for i in range(make_fixtures.FRAMES)]
    assert raw[2].stamp_ns == raw[2].log_time_ns  # zero stamp: the log time
    assert [f.stamp_ns for i, f in enumerate(raw) if i != 2] == [t for i, t in enumerate(expected) if i != 2]
    assert [f.stamp_ns for f in comp] == expected  # frame 3 had nanosec >= 1e9


def test_pixel_decoders_reproduce_the_picture() -> None:
    rgb = make_fixtures.small(make_fixtures.scene(0), 160)
    with open_recording(FIXTURES / "ros1.bag") as rec:
        first = next(iter(rec.messages(["/camera/rgb/image_raw"])))
        assert np.array_equal(to_frame(first, rec.deserialise(first)).rgb, rgb)  # rgb8: exact
    for name, topic, tolerance in [
        ("ros2_sqlite3", "/camera/image_raw", 2),
        ("ros2_mcap", "/camera/image_raw", 4),
        ("foxglove_protobuf.mcap", "/cam/raw", 0),
    ]:
        with open_recording(FIXTURES / name) as rec:
            m = next(iter(rec.messages([topic])))
            got = to_frame(m, rec.deserialise(m)).rgb.astype(int)
        err = np.abs(got - rgb.astype(int))[
            2:-2, 2:-2
        ].mean()  # demosaicing and chroma subsampling blur edges
        assert err <= max(tolerance, 0.01), (name, err)


def test_a_ros2_bag_directory_named_dot_bag(tmp_path: Path) -> None:
    odd = tmp_path / "pick_2024.bag"
    shutil.copytree(FIXTURES / "ros2_sqlite3", odd)
    with open_recording(odd) as rec:
        assert rec.container is Container.ROS2 and rec.storage == "sqlite3 storage"


def fields(
    encoding: str, data: bytes, w: int = 4, h: int = 2, step: int = 0, big: bool = False
) -> ImageFields:
    return ImageFields(0, "f", False, data, w, h, encoding, step, big)


def test_step_padding_and_endianness() -> None:
    a = np.arange(2 * 4, dtype=np.uint16).reshape(2, 4) * 1000
    padded = np.zeros((2, 12), np.uint8)
    padded[:, :8] = np.frombuffer(a.astype(">u2").tobytes(), np.uint8).reshape(2, 8)
    big = decode_pixels(fields("mono16", padded.tobytes(), step=12, big=True))
    little = decode_pixels(fields("mono16", a.astype("<u2").tobytes()))
    assert np.array_equal(big, little) and big[0, 0, 0] == 0 and big[1, 3, 0] == 255


@pytest.mark.parametrize("encoding", sorted(PIXEL_FORMATS))
def test_every_pixel_encoding_decodes(encoding: str) -> None:
    fmt = PIXEL_FORMATS[encoding]
    n = 4 * 2 * fmt.channels * np.dtype(fmt.dtype).itemsize
    out = decode_pixels(fields(encoding, bytes(range(n))))
    assert out.shape == (2, 4, 3) and out.dtype == np.uint8


@pytest.mark.parametrize(
    ("f", "message"),
    [
        (fields("rgb8", b"\0" * 10), r"data length 10 does not match step x height = 12 x 2"),
        (fields("rgb8", b"\0" * 24, step=8), r"step 8 is less than width x bytes per pixel = 12"),
        (
            fields("rgb8", b"", w=200_000, h=200_000),
            r"image size 200000x200000 is over the limit of 64000000 pixels",
        ),
        (fields("32FC1", b"\0" * 32), r"unsupported pixel encoding '32FC1'; supported: rgb8"),
    ],
)
def test_bad_raw_images_are_frame_errors(f: ImageFields, message: str) -> None:
    with pytest.raises(FrameError, match=message):
        decode_pixels(f)


def test_compressed_images_trust_the_magic_bytes() -> None:
    _ok, png = cv2.imencode(".png", np.zeros((4, 4, 3), np.uint8))
    img = decode_compressed(ImageFields(0, "", True, png.tobytes(), encoding="bgr8; jpeg compressed bgr8"))
    assert img.shape == (4, 4, 3)
    with pytest.raises(FrameError, match="neither JPEG nor PNG"):
        decode_compressed(ImageFields(0, "", True, b"GIF89a...", encoding="jpeg"))
    with pytest.raises(FrameError, match="corrupt JPEG"):
        decode_compressed(ImageFields(0, "", True, b"\xff\xd8\xff\xe0" + b"\0" * 20, encoding="jpeg"))


# --- bad containers -------------------------------------------------------------------------------------


def small_chunk_mcap(path: Path) -> Path:
    """The protobuf fixture rewritten with small chunks, so that truncation keeps some of them."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with (FIXTURES / "foxglove_protobuf.mcap").open("rb") as src, path.open("wb") as dst:
        reader = make_reader(src)
        w = Writer(dst, chunk_size=20_000)
        w.start()
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages():
            assert schema is not None
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id]
                )
            w.add_message(channels[channel.id], message.log_time, message.data, message.publish_time)
        w.finish()
    return path


def test_truncated_mcap_is_read_up_to_the_damage(tmp_path: Path, tiny_model: Path) -> None:
    full = small_chunk_mcap(tmp_path / "full.mcap")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size * 6 // 10])
    with open_recording(cut) as rec:
        got = [m for m in rec.messages() if "Image" in m.channel.msgtype]
        assert 0 < len(got) < 12
        assert rec.stopped is not None and "truncated at byte" in rec.stopped
    out = tmp_path / "out.mcap"
    result = CliRunner().invoke(
        cli,
        [
            "run",
            str(cut),
            "-o",
            str(out),
            "--model",
            str(tiny_model),
            "--device",
            "cpu",
            "--summary-json",
            str(tmp_path / "s.json"),
        ],
    )
    assert result.exit_code == 3, result.output
    assert "input damaged: truncated at byte" in result.output
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["complete"] is False and summary["frames_in"] == summary["frames_ok"] == len(got)
    assert summary["status"] == "damaged" and summary["damage"][0]["reason"].startswith("truncated")


def test_crc_error_is_reported(tmp_path: Path) -> None:
    full = small_chunk_mcap(tmp_path / "full.mcap")
    data = bytearray(full.read_bytes())
    data[3000] ^= 0xFF  # inside the first chunk's compressed records
    bad = tmp_path / "crc.mcap"
    bad.write_bytes(bytes(data))
    with open_recording(bad) as rec:
        got = list(rec.messages())
        assert rec.stopped is None  # the damaged chunk is skipped, reading goes on to the end
        assert len(rec.losses) == 1 and "CRC" in rec.losses[0].reason
        assert len(got) + (rec.losses[0].messages or 0) == 18  # 12 images and 6 notes


@pytest.mark.parametrize(
    ("content", "message"),
    [(b"", r"empty file \(0 bytes\)"), (b"PK\x03\x04zipfile", r"not a recording graspbag can read")],
)
def test_bad_files(tmp_path: Path, content: bytes, message: str) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(content)
    with pytest.raises(RecordingError, match=message):
        open_recording(p)
    result = CliRunner().invoke(cli, ["info", str(p)])
    assert result.exit_code == 1 and "Traceback" not in result.output


def test_no_image_topic_lists_the_topics(tmp_path: Path, tiny_model: Path) -> None:
    from mcap.writer import Writer

    p = tmp_path / "notes.mcap"
    with p.open("wb") as f:
        w = Writer(f)
        w.start()
        ch = w.register_channel("/notes", "json", w.register_schema("Note", "jsonschema", b"{}"))
        w.add_message(ch, 1, b"{}", 1)
        w.finish()
    result = CliRunner().invoke(
        cli, ["run", str(p), "-o", str(tmp_path / "o.mcap"), "--model", str(tiny_model)]
    )
    assert result.exit_code == 1
    assert "no image topic; topics here: /notes (Note)" in result.output
    assert not (tmp_path / "o.mcap").exists()
    wrong = CliRunner().invoke(
        cli,
        [
            "run",
            str(FIXTURES / "ros1.bag"),
            "-o",
            str(tmp_path / "o.mcap"),
            "--model",
            str(tiny_model),
            "--topic",
            "/robot/status",
        ],
    )
    assert wrong.exit_code == 1 and "--topic /robot/status is not an image topic" in wrong.output


def test_not_a_checkpoint(tmp_path: Path) -> None:
    junk = tmp_path / "model.pt"
    junk.write_text("not weights")
    result = CliRunner().invoke(
        cli, ["run", str(FIXTURES / "ros1.bag"), "-o", str(tmp_path / "o.mcap"), "--model", str(junk)]
    )
    assert result.exit_code == 1 and "model.pt: not a graspbag checkpoint" in result.output


def test_corrupt_frames_become_error_records(tmp_path: Path, tiny_model: Path) -> None:
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from graspbag.schemas import protobuf_schema
    from mcap.writer import Writer

    p = tmp_path / "mixed.mcap"
    with p.open("wb") as f:
        w = Writer(f)
        w.start()
        ch = w.register_channel(
            "/cam", "protobuf", w.register_schema("foxglove.RawImage", "protobuf", protobuf_schema(RawImage))
        )
        good = RawImage(width=8, height=8, encoding="rgb8", step=24, data=bytes(range(192)))
        short = RawImage(width=8, height=8, encoding="rgb8", step=24, data=b"\0" * 100)
        odd = RawImage(width=8, height=8, encoding="xyz16", step=24, data=b"\0" * 192)
        for i, m in enumerate([good, short, odd, good]):
            w.add_message(ch, 10 + i, m.SerializeToString(), 10 + i)
        w.add_message(ch, 20, b"\xff\xff\xff garbage", 20)
        w.finish()
    out = tmp_path / "o.mcap"
    result = CliRunner().invoke(
        cli,
        [
            "run",
            str(p),
            "-o",
            str(out),
            "--model",
            str(tiny_model),
            "--summary-json",
            str(tmp_path / "s.json"),
        ],
    )
    assert result.exit_code == 3, result.output
    s = json.loads((tmp_path / "s.json").read_text())
    assert (s["frames_in"], s["frames_ok"], s["frames_failed"]) == (5, 2, 3)
    assert s["frames_in"] == s["frames_ok"] + s["frames_failed"]
    assert any("/cam @ 11 ns: data length 100 does not match" in e for e in s["errors"])
    assert any("unsupported pixel encoding 'xyz16'" in e for e in s["errors"])
    assert any("@ 20 ns: cannot deserialise foxglove.RawImage" in e for e in s["errors"])
    from graspbag.io.outputs import FRAME_ERROR, records

    errors = [r for _, _, r in records(out, FRAME_ERROR)]
    assert [e["log_time_ns"] for e in errors] == [11, 12, 20]


def test_existing_output_is_kept_without_force(tmp_path: Path, tiny_model: Path) -> None:
    out = tmp_path / "o.mcap"
    out.write_bytes(b"precious")
    result = CliRunner().invoke(
        cli, ["run", str(FIXTURES / "ros1.bag"), "-o", str(out), "--model", str(tiny_model)]
    )
    assert result.exit_code == 1 and "already exists; pass --force" in result.output
    assert out.read_bytes() == b"precious"
    assert not list(tmp_path.glob(".o.mcap.*"))


def test_interrupted_run_leaves_a_valid_output_marked_incomplete(tmp_path: Path, tiny_model: Path) -> None:
    from mcap.reader import make_reader

    from graspbag.run.cancel import Cancel
    from graspbag.run.config import RunConfig
    from graspbag.run.pipeline import run

    out = tmp_path / "o.mcap"
    cancel = Cancel()

    def progress(done: int, total: int | None) -> None:
        cancel.cancel()

    summary = run(
        RunConfig(FIXTURES / "ros1.bag", out, checkpoint=tiny_model, batch_size=2, device="cpu"),
        progress,
        cancel,
    )
    assert summary.status == "interrupted" and summary.exit_code == 4 and summary.output == str(out)
    with out.open("rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    saved = meta["graspbag.summary"]
    assert saved["complete"] == "false" and saved["status"] == "interrupted"
    assert int(saved["frames_in"]) == int(saved["frames_ok"]) + int(saved["frames_failed"])
    assert not list(tmp_path.glob("*.part"))


# --- graspbag run on every fixture, checked by Foxglove's own reader -------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_run_output_pairs_in_foxglove(name: str, tmp_path: Path, tiny_model: Path) -> None:
    out = tmp_path / "out.mcap"
    result = CliRunner().invoke(
        cli,
        [
            "run",
            str(FIXTURES / name),
            "-o",
            str(out),
            "--model",
            str(tiny_model),
            "--device",
            "cpu",
            "--batch-size",
            "4",
            "--summary-json",
            str(tmp_path / "s.json"),
        ],
    )
    assert result.exit_code == 0, result.output
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["frames_in"] == s["frames_ok"] == 2 * make_fixtures.FRAMES and s["complete"] is True
    assert set(s["latency_ms"]) == {"decode", "preprocess", "inference", "ranking", "write"}
    # The summary's percentiles are those of the per-frame latency records the output carries.
    from graspbag.io.outputs import LATENCY, records

    frames = [r for _, _, r in records(out, LATENCY)]
    assert len(frames) == s["frames_ok"]
    for stage, got in s["latency_ms"].items():
        values = [f[f"{stage}_ms"] for f in frames]
        expected = np.percentile(values, [50, 95, 99])
        assert [got["p50"], got["p95"], got["p99"]] == pytest.approx(expected, abs=2e-3), stage
    with open_recording(out) as rec:
        topics = {st.channel.topic: st.count for st in rec.topics()}
    for t in [t for t in topics if not t.startswith("/graspbag")]:
        for suffix in ("annotations", "heatmap", "hypotheses"):
            assert topics[f"/graspbag{t}/{suffix}"] == make_fixtures.FRAMES
    assert topics["/graspbag/latency"] == 2 * make_fixtures.FRAMES
    [report] = viewer(out)
    assert report["unpaired"] == 0 and report["annotations"] >= 2 * make_fixtures.FRAMES


def test_a_failing_run_leaves_no_half_written_file(
    tmp_path: Path, tiny_model: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from graspbag.model.inference import Predictor
    from graspbag.run.config import RunConfig
    from graspbag.run.pipeline import run

    def broken(self: Predictor, pixels: torch.Tensor) -> torch.Tensor:
        raise RuntimeError("out of memory (simulated)")

    monkeypatch.setattr(Predictor, "maps", broken)
    out = tmp_path / "o.mcap"
    with pytest.raises(RuntimeError, match="simulated"):
        run(RunConfig(FIXTURES / "ros1.bag", out, checkpoint=tiny_model, batch_size=2, device="cpu"))
    assert not out.exists() and not list(tmp_path.iterdir())


def test_a_graspbag_output_can_be_run_again(tmp_path: Path, tiny_model: Path) -> None:
    first, second = tmp_path / "a.mcap", tmp_path / "b.mcap"
    runner = CliRunner()
    assert (
        runner.invoke(
            cli, ["run", str(FIXTURES / "foxglove_json.mcap"), "-o", str(first), "--model", str(tiny_model)]
        ).exit_code
        == 0
    )
    result = runner.invoke(
        cli,
        [
            "run",
            str(first),
            "-o",
            str(second),
            "--model",
            str(tiny_model),
            "--summary-json",
            str(tmp_path / "s.json"),
        ],
    )
    assert result.exit_code == 0, result.output
    per_topic = json.loads((tmp_path / "s.json").read_text())["per_topic"]
    assert set(per_topic) == {"/cam/raw", "/cam/compressed"}  # not the heatmaps


def test_jpeg_frames_decode_to_opencvs_pixels(tmp_path: Path) -> None:
    """The JPEG decoder (simplejpeg) gives exactly the pixels OpenCV's gave, so the network's input and
    the hypotheses are those of the writer before it: every JPEG frame of the fixtures and of the
    bench's generated recording, and the gray, progressive and 4:4:4 kinds."""
    from graspbag.bench.common import synthetic_recording

    datas = []
    for path in [*sorted(FIXTURES.glob("*.mcap")), FIXTURES / "ros1.bag", FIXTURES / "ros2_sqlite3",
                 synthetic_recording(tmp_path / "bench.mcap", 8)]:  # fmt: skip
        with open_recording(path) as rec:
            for m in rec.messages():
                data = getattr(rec.deserialise(m), "data", b"")
                if (
                    isinstance(data, (bytes, bytearray, memoryview, np.ndarray))
                    and bytes(data[:3]) == b"\xff\xd8\xff"
                ):
                    datas.append(bytes(data))
    rgb = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    for params in (
        [cv2.IMWRITE_JPEG_PROGRESSIVE, 1],
        [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444],
    ):
        datas.append(bytes(cv2.imencode(".jpg", rgb, params)[1].tobytes()))
    datas.append(bytes(cv2.imencode(".jpg", rgb[:, :, 0])[1].tobytes()))  # gray
    assert len(datas) >= 20
    for data in datas:
        ours = decode_compressed(ImageFields(0, "", True, data, encoding="jpeg"))
        opencv = np.asarray(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR))[:, :, ::-1]
        assert np.array_equal(ours, opencv)


RGB = (200, 100, 30)  #: a colour whose channels all differ, so any swap shows
_BY_LETTER = {"r": RGB[0], "g": RGB[1], "b": RGB[2]}


@pytest.mark.parametrize(
    ("encoding", "pixel"),
    [
        ("rgb8", [200, 100, 30]),
        ("bgr8", [30, 100, 200]),
        ("rgba8", [200, 100, 30, 255]),
        ("bgra8", [30, 100, 200, 255]),
        ("8UC3", [30, 100, 200]),  # OpenCV's order, as cv_bridge writes it
    ],
)
def test_colour_encodings_give_the_colour(encoding: str, pixel: list[int]) -> None:
    out = decode_pixels(fields(encoding, bytes(pixel * 8)))
    assert (out == RGB).all(), out[0, 0]


@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
def test_bayer_patterns_give_the_colour(pattern: str) -> None:
    """A uniform colour mosaicked by the pattern's name (first row, then second row) demosaics to it:
    a pattern taken for another would swap red and blue, or green with one of them."""
    w, h = 8, 6
    cell = np.array(
        [[_BY_LETTER[pattern[0]], _BY_LETTER[pattern[1]]], [_BY_LETTER[pattern[2]], _BY_LETTER[pattern[3]]]]
    )
    mosaic = np.tile(cell, (h // 2, w // 2)).astype(np.uint8)
    out = decode_pixels(fields(f"bayer_{pattern}8", mosaic.tobytes(), w=w, h=h))
    assert np.abs(out[1:-1, 1:-1].astype(int) - RGB).max() <= 1, out[2, 2]


def test_packed_yuv_orders_give_one_colour() -> None:
    """The same Y, U, V in UYVY (yuv422, uyvy) and YUYV (yuyv, yuv422_yuy2) byte order decode alike,
    and V above U is a red: a byte order taken for the other would give another colour."""
    y, u, v = 120, 90, 200
    uyvy, yuyv = bytes([u, y, v, y] * 4), bytes([y, u, y, v] * 4)
    colours = [
        decode_pixels(fields(e, data))
        for e, data in (("yuv422", uyvy), ("uyvy", uyvy), ("yuyv", yuyv), ("yuv422_yuy2", yuyv))
    ]
    assert all(np.array_equal(c, colours[0]) for c in colours)
    r, g, b = (int(x) for x in colours[0][0, 0])
    assert r > g and r > b, (r, g, b)
    swapped = decode_pixels(fields("uyvy", yuyv))  # the wrong order for the bytes
    assert not np.array_equal(swapped, colours[0])
