"""Damaged and hostile inputs: nothing is lost but what is damaged, and it is said; no traceback, no
hang, bounded memory, the input never destroyed, every option checked before the model loads."""

from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import struct
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from click.testing import CliRunner, Result
from graspbag.cli.main import cli

from graspbag.io.images import FrameError, ImageFields, decode_compressed, decode_pixels
from graspbag.io.recordings import open_recording
from tests import hostile
from tests.helpers import FIXTURES, channels_of, graspbag_run, invoke, viewer

# --- output channels and names ------------------------------------------------------------------------


def test_two_channels_on_one_topic_keep_their_own_schemas(tmp_path: Path, tiny_model: Path) -> None:
    """A ROS 2 sensor_msgs/Image channel and a protobuf foxglove.RawImage channel on one topic."""
    from graspbag.schemas import protobuf_schema
    from mcap.reader import make_reader
    from mcap.writer import Writer

    src = FIXTURES / "ros2_mcap" / "ros2_mcap.mcap"
    mixed = tmp_path / "mixed.mcap"
    with src.open("rb") as f, mixed.open("wb") as g:
        w = Writer(g)
        w.start()
        cdr = None
        for schema, channel, message in make_reader(f).iter_messages(topics=["/camera/image_raw"]):
            if cdr is None:
                assert schema is not None
                cdr = w.register_channel(
                    "/cam",
                    channel.message_encoding,
                    w.register_schema(schema.name, schema.encoding, schema.data),
                )
            w.add_message(cdr, message.log_time, message.data, message.log_time)
        from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

        pb = w.register_channel(
            "/cam", "protobuf", w.register_schema("foxglove.RawImage", "protobuf", protobuf_schema(RawImage))
        )
        for i in range(3):
            t = hostile.T0 + 10**9 + i * hostile.PERIOD
            w.add_message(pb, t, hostile.raw_image(hostile.picture(i), t), t)
        w.finish()
    out = tmp_path / "out.mcap"
    result, s = graspbag_run(mixed, out, tiny_model)
    assert result.exit_code == 0, result.output
    assert s["frames_ok"] == 6 + 3
    # One schema per output topic (the viewer decodes a topic with its first channel's schema): the
    # first channel keeps /cam, the second is the source /cam~2 with outputs of its own.
    cam = sorted(c for c in channels_of(out) if c[0].startswith("/cam"))
    assert cam == [("/cam", "sensor_msgs/msg/Image", "cdr"), ("/cam~2", "foxglove.RawImage", "protobuf")]
    [report] = viewer(out)
    assert report["undecodable"] == 0 and report["unpaired"] == 0


def test_redefined_channel_id_is_read_on_its_own_topic(tmp_path: Path, tiny_model: Path) -> None:
    """Channel id 1 is /a, then a later Channel record redefines it as /b (hostile, unchunked)."""
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from graspbag.schemas import protobuf_schema
    from mcap.data_stream import RecordBuilder
    from mcap.records import Channel, DataEnd, Footer, Header, Message, Schema

    b = RecordBuilder()
    Header(profile="", library="hostile").write(b)
    Schema(id=1, name="foxglove.RawImage", encoding="protobuf", data=protobuf_schema(RawImage)).write(b)
    for k, topic in enumerate(["/a", "/b"]):
        Channel(id=1, topic=topic, message_encoding="protobuf", schema_id=1, metadata={}).write(b)
        t = hostile.T0 + k * hostile.PERIOD
        Message(
            channel_id=1,
            sequence=k,
            log_time=t,
            publish_time=t,
            data=hostile.raw_image(hostile.picture(k), t),
        ).write(b)
    DataEnd(data_section_crc=0).write(b)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(b)
    path = tmp_path / "redef.mcap"
    path.write_bytes(b"\x89MCAP0\r\n" + b.end() + b"\x89MCAP0\r\n")
    with open_recording(path) as rec:
        assert [m.channel.topic for m in rec.messages()] == ["/a", "/b"]
    out = tmp_path / "out.mcap"
    result, _s = graspbag_run(path, out, tiny_model)
    assert result.exit_code == 0, result.output
    with open_recording(out) as rec:
        counts = {st.channel.topic: st.count for st in rec.topics()}
    assert counts["/a"] == counts["/b"] == 1 and counts["/graspbag/b/annotations"] == 1


def test_input_topics_never_land_in_graspbags_own_channels(tmp_path: Path, tiny_model: Path) -> None:
    """An image topic named /graspbag/errors, and `cam` beside `/cam`."""
    inp = hostile.write_mcap(
        tmp_path / "names.mcap",
        {"/graspbag/errors": "foxglove.RawImage", "cam": "foxglove.RawImage", "/cam": "foxglove.RawImage"},
        [
            (
                topic,
                hostile.T0 + i * hostile.PERIOD + k,
                hostile.raw_image(hostile.picture(i), hostile.T0 + i * hostile.PERIOD + k),
            )
            for i in range(3)
            for k, topic in enumerate(["/graspbag/errors", "cam", "/cam"])
        ],
    )
    out = tmp_path / "out.mcap"
    result, s = graspbag_run(
        inp, out, tiny_model, "--topic", "/graspbag/errors", "--topic", "cam", "--topic", "/cam"
    )
    assert result.exit_code == 0, result.output
    assert s["frames_ok"] == 9
    chans = channels_of(out)
    errors = [c for c in chans if c[0] == "/graspbag/errors"]
    assert all(c[1] == "graspbag.FrameError" for c in errors)  # no image lands there
    assert ("/input/graspbag/errors", "foxglove.RawImage", "protobuf") in chans
    with open_recording(out) as rec:
        counts = {st.channel.topic: st.count for st in rec.topics()}
    assert counts["/graspbag/cam/annotations"] == 3 and counts["/graspbag/cam~2/annotations"] == 3
    assert counts["/graspbag/graspbag/errors/annotations"] == 3
    viewer(out)


# --- damaged containers ---------------------------------------------------------------------------------


def test_a_bit_flipped_chunk_loses_only_its_frames(tmp_path: Path, tiny_model: Path) -> None:
    full = hostile.raw_frames_mcap(tmp_path / "full.mcap", 20, chunk_size=18_000)
    chunks = hostile.chunk_offsets(full)
    assert len(chunks) == 10
    a, b = chunks[3]
    bad = hostile.flip_byte(full, tmp_path / "flip.mcap", (a + b) // 2)
    with open_recording(bad) as rec:
        got = list(rec.messages())
        [loss] = rec.losses
    assert len(got) == 18 and loss.messages == 2 and "CRC" in loss.reason
    assert loss.byte_start == a and loss.byte_end == b and loss.start_ns is not None
    out = tmp_path / "out.mcap"
    result, s = graspbag_run(bad, out, tiny_model)
    assert result.exit_code == 3, result.output
    assert s["frames_ok"] == 18 and s["complete"] is False and s["status"] == "damaged"
    assert s["damage"][0]["messages"] == 2 and s["damage"][0]["bytes"] == [a, b]
    assert f"input damaged: skipped bytes {a}..{b}" in result.output
    from mcap.reader import make_reader

    with out.open("rb") as f:
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    assert json.loads(meta["graspbag.summary"]["damage"])[0]["reason"] == "chunk CRC mismatch"


def test_a_damaged_record_header_is_skipped_by_resynchronising(tmp_path: Path) -> None:
    full = hostile.raw_frames_mcap(tmp_path / "full.mcap", 20, chunk_size=18_000)
    a, _b = hostile.chunk_offsets(full)[5]
    data = bytearray(full.read_bytes())
    data[a] = 0x00  # the opcode
    data[a + 3] ^= 0xFF  # and the length
    bad = tmp_path / "hdr.mcap"
    bad.write_bytes(bytes(data))
    with open_recording(bad) as rec:
        got = list(rec.messages())
        [loss] = rec.losses
    assert len(got) == 18 and loss.messages == 2 and "damaged record header" in loss.reason


def test_a_truncated_single_chunk_is_damage_not_no_image_topic(tmp_path: Path, tiny_model: Path) -> None:
    full = hostile.raw_frames_mcap(tmp_path / "one.mcap", 4)
    cut = tmp_path / "cut.mcap"
    a, b = hostile.chunk_offsets(full)[0]
    cut.write_bytes(full.read_bytes()[: (a + b) // 2])
    result, _ = graspbag_run(cut, tmp_path / "out.mcap", tiny_model)
    assert result.exit_code == 3, result.output
    assert "input damaged" in result.output and "truncated" in result.output
    assert "no image topic" not in result.output and not (tmp_path / "out.mcap").exists()


def test_a_chunk_that_inflates_to_512_mib_is_refused_at_once(
    tmp_path: Path, tiny_model: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Refused from its declared size, before a byte is inflated."""
    import zstandard

    bomb = hostile.inflating_chunk_mcap(tmp_path / "bomb.mcap")
    with monkeypatch.context() as m:
        m.setattr(zstandard, "ZstdDecompressor", lambda *a, **k: pytest.fail("the chunk was inflated"))
        info = invoke("info", str(bomb), "--json")
    report = json.loads(info.output.splitlines()[0])
    assert "over the 268435456-byte limit" in report["damage"][0]["reason"]
    result, _ = graspbag_run(bomb, tmp_path / "out.mcap", tiny_model)
    assert result.exit_code == 3 and "input damaged" in result.output


def test_a_chunk_that_inflates_past_what_it_declares_is_refused(tmp_path: Path) -> None:
    import zstandard
    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk, Footer, Header

    b = RecordBuilder()
    Header(profile="", library="hostile").write(b)
    data = zstandard.ZstdCompressor().compress(b"\x05" * 10_000_000)  # starts like a Message record
    Chunk(
        compression="zstd",
        data=data,
        message_start_time=1,
        message_end_time=2,
        uncompressed_crc=0,
        uncompressed_size=100,
    ).write(b)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(b)
    path = tmp_path / "liar.mcap"
    path.write_bytes(b"\x89MCAP0\r\n" + b.end() + b"\x89MCAP0\r\n")
    with open_recording(path) as rec:
        assert list(rec.messages()) == []
        assert "decompresses to more bytes, declared 100" in rec.losses[0].reason


@pytest.mark.parametrize("compression", ["bz2", "lz4"])
def test_a_corrupt_ros1_chunk_loses_only_its_frames(
    tmp_path: Path, tiny_model: Path, compression: str
) -> None:
    bag = hostile.ros1_bag(tmp_path / f"{compression}.bag", 30, compression)
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as r:
        bag1: Any = r.readers[0]
        chunks = sorted(bag1.chunks.values(), key=lambda c: c.datapos)
    victim = chunks[len(chunks) // 2]
    data = bytearray(bag.read_bytes())
    for k in range(16):
        # bz2 checks a CRC per block; an lz4 block has none, so break its frame header there
        data[victim.datapos + (victim.datasize // 2 if compression == "bz2" else 0) + k] ^= 0xA5
    bad = tmp_path / f"bad-{compression}.bag"
    bad.write_bytes(bytes(data))
    out = tmp_path / "out.mcap"
    result, s = graspbag_run(bad, out, tiny_model)
    assert result.exit_code == 3, result.output
    assert s["complete"] is False and s["status"] == "damaged"
    lost = sum(d["messages"] for d in s["damage"])
    assert lost > 0 and s["frames_ok"] + lost == 30, (s["frames_ok"], s["damage"])
    assert "damaged chunk" in s["damage"][0]["reason"]


def test_damaged_ros2_sqlite_pages_lose_only_their_messages(tmp_path: Path, tiny_model: Path) -> None:
    bag = hostile.ros2_sqlite_bag(tmp_path / "bag", 40)
    db = next(bag.glob("*.db3"))
    con = sqlite3.connect(db)
    page = con.execute("PRAGMA page_size").fetchone()[0]
    con.close()
    data = bytearray(db.read_bytes())
    victim = int(len(data) // page * 0.7)  # a b-tree page of the messages table
    data[victim * page : victim * page + 100] = b"\xde\xad\xbe\xef" * 25
    db.write_bytes(bytes(data))
    out = tmp_path / "out.mcap"
    result, s = graspbag_run(bag, out, tiny_model)
    assert "Traceback" not in result.output
    assert result.exit_code == 3, result.output
    assert s["complete"] is False and s["status"] == "damaged" and s["stopped"] is None
    [loss] = s["damage"]
    assert "damaged database pages" in loss["reason"] and loss["bytes"] is None
    assert s["frames_ok"] + loss["messages"] == 40 and loss["messages"] >= 1


# --- hostile inputs -------------------------------------------------------------------------------------


def test_the_output_can_never_be_the_input(tmp_path: Path, tiny_model: Path) -> None:
    inp = tmp_path / "in.mcap"
    shutil.copy(FIXTURES / "foxglove_json.mcap", inp)
    before = inp.read_bytes()
    for out in (inp, tmp_path / "link.mcap", tmp_path / "." / "in.mcap"):
        if out.name == "link.mcap":
            out.symlink_to(inp)
        result = invoke("run", str(inp), "-o", str(out), "--model", str(tiny_model), "--force")
        assert result.exit_code == 1 and "which this run reads" in result.output, result.output
    assert (
        invoke("run", str(inp), "-o", str(tiny_model), "--model", str(tiny_model), "--force").exit_code == 1
    )
    assert inp.read_bytes() == before


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (hostile.png_declaring(20000, 20000), "declared PNG size 20000x20000 is over the limit"),
        (hostile.jpeg_declaring(12000, 12000), "declared JPEG size 12000x12000 is over the limit"),
        (hostile.jpeg_bytes(hostile.picture(1))[:-300], "truncated JPEG"),
        (hostile.png_bytes(hostile.picture(1))[:-20], "truncated PNG"),
        (
            hostile.png_with_iend_holding_data(hostile.picture(1)),
            r"the IEND chunk at byte \d+ declares 4 bytes",
        ),
        (hostile.jpeg_declaring(1, 65535), "a side is over the limit of 65500"),
    ],
)
def test_compressed_bombs_are_refused_before_decoding(data: bytes, message: str) -> None:
    with pytest.raises(FrameError, match=message):
        decode_compressed(ImageFields(0, "", True, data, encoding="jpeg"))


def test_bytes_after_an_empty_iend_are_ignored() -> None:
    """What follows a PNG's (empty) IEND is not read, by OpenCV or by the chunk walk: such a file decodes."""
    rgb = hostile.picture(1)
    data = hostile.png_bytes(rgb) + struct.pack(">I", 3 << 30) + b"IDAT" + b"\0" * 16
    assert np.array_equal(decode_compressed(ImageFields(0, "", True, data, encoding="png")), rgb)


def test_a_long_thin_raw_image_is_a_frame_error() -> None:
    with pytest.raises(FrameError, match="a side is over the limit of 65500"):
        decode_pixels(ImageFields(0, "", False, b"\0" * 70000 * 3, 70000, 1, "rgb8", 70000 * 3))


def test_a_long_encoding_string_is_cut_in_messages(tmp_path: Path, tiny_model: Path) -> None:
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    m = RawImage(width=8, height=8, encoding="x" * 1_000_000, step=24, data=b"\0" * 192)
    m.timestamp.seconds = 1_700_000_000
    inp = hostile.write_mcap(
        tmp_path / "enc.mcap", {"/cam": "foxglove.RawImage"}, [("/cam", hostile.T0, m.SerializeToString())]
    )
    result, s = graspbag_run(inp, tmp_path / "out.mcap", tiny_model)
    assert result.exit_code == 3
    assert len(result.output) < 5000 and len(json.dumps(s)) < 20000
    assert "(1000002 characters)" in s["errors"][0]


@pytest.mark.parametrize("threads", ["1", "3"])
def test_an_absurd_timestamp_is_a_frame_error_and_the_run_goes_on(
    tmp_path: Path, tiny_model: Path, threads: str
) -> None:
    """Also with frames decoded ahead on stage threads: the failed one is an error record in its place."""
    inp = hostile.json_raw_image_mcap(tmp_path / "ts.mcap", [1_700_000_000, 10**20, 1_700_000_001])
    out = tmp_path / "out.mcap"
    result, s = graspbag_run(inp, out, tiny_model, "--io-threads", threads)
    assert result.exit_code == 3, result.output
    assert (s["frames_ok"], s["frames_failed"]) == (2, 1)
    assert "outside 0 .. 2**63 ns" in s["errors"][0]
    assert out.exists() and not list(tmp_path.glob("*.part"))


def test_a_fifo_is_refused_without_hanging(tmp_path: Path, tiny_model: Path) -> None:
    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    for args in (
        ["info", str(fifo)],
        ["run", str(fifo), "-o", str(tmp_path / "o.mcap"), "--model", str(tiny_model)],
    ):
        done: list[Result] = []

        def call(a: list[str] = args, into: list[Result] = done) -> None:
            into.append(CliRunner().invoke(cli, a))

        thread = threading.Thread(target=call, daemon=True)
        thread.start()
        thread.join(timeout=30)
        assert done, f"graspbag {args[0]} hangs on a FIFO"
        assert (
            done[0].exit_code == 1
            and "a FIFO; graspbag reads recordings from regular files only" in done[0].output
        )


def test_frames_in_flight_are_bounded_in_bytes(tmp_path: Path, tiny_model: Path) -> None:
    """40 frames of 600x600 PNG (1 MB of pixels each) through a 4 MB budget."""
    import cv2
    import numpy as np

    frames = []
    for i in range(40):
        rgb = cv2.resize(hostile.picture(i), (600, 600), interpolation=cv2.INTER_NEAREST)
        t = hostile.T0 + i * hostile.PERIOD
        frames.append(("/cam", t, hostile.compressed_image(hostile.png_bytes(rgb), t, "png")))
    inp = hostile.write_mcap(tmp_path / "big.mcap", {"/cam": "foxglove.CompressedImage"}, frames)
    from graspbag.run.config import RunConfig
    from graspbag.run.pipeline import run

    one_frame = 600 * 600 * 3
    summary = run(
        RunConfig(
            inp,
            tmp_path / "out.mcap",
            checkpoint=tiny_model,
            batch_size=8,
            device="cpu",
            max_inflight_bytes=4 * one_frame,
        )
    )
    assert summary.frames_ok == 40 and summary.status == "ok"
    assert one_frame <= summary.inflight_peak_bytes <= 5 * one_frame
    assert np.isfinite(summary.fps)


@pytest.mark.parametrize(
    ("option", "message"),
    [
        (["--roi", "0,0,0"], "SIDE >= 2"),
        (["--roi", "-5,0,100"], "X0 and Y0 must be >= 0"),
        (["--roi", "1,2"], "three integers"),
        (["--batch-size", "0"], "must be at least 1"),
        (["--start", "nan"], "not a time in seconds"),
        (["--start", "1e300"], "not a time in seconds"),
        (["--start", "1700000010", "--end", "1700000000"], "--start must be before --end"),
        (["-o", ""], "the output path is empty"),
    ],
)
def test_bad_options_are_usage_errors_before_anything_loads(
    option: list[str], message: str, tmp_path: Path
) -> None:
    # The model path is not a checkpoint: an error about it would mean the options were checked too late.
    args = [
        "run",
        str(FIXTURES / "foxglove_json.mcap"),
        "-o",
        str(tmp_path / "o.mcap"),
        "--model",
        str(FIXTURES / "ros1.bag"),
    ]
    result = CliRunner().invoke(cli, args + option)
    assert result.exit_code == 2, result.output
    assert message in result.output and "Traceback" not in result.output


def test_roi_outside_the_image_warns(tmp_path: Path, tiny_model: Path) -> None:
    result, s = graspbag_run(
        FIXTURES / "foxglove_json.mcap", tmp_path / "o.mcap", tiny_model, "--roi", "100,100,400"
    )
    assert result.exit_code == 0, result.output
    assert "reaches outside the" in result.output and s["warnings"]


@pytest.mark.parametrize(
    ("where", "message"),
    [
        ("file/o.mcap", "is not a directory"),
        ("x" * 300 + ".mcap", "names must be under 200"),
        ("/proc/graspbag.mcap", "cannot write in /proc"),
    ],
)
def test_unwritable_outputs_fail_before_the_model_loads(tmp_path: Path, where: str, message: str) -> None:
    (tmp_path / "file").write_text("a file, not a directory")
    out = where if where.startswith("/") else str(tmp_path / where)
    # The model path is not a checkpoint: an error about it would mean the output was checked too late.
    result = CliRunner().invoke(
        cli, ["run", str(FIXTURES / "foxglove_json.mcap"), "-o", out, "--model", str(FIXTURES / "ros1.bag")]
    )
    assert result.exit_code == 1, result.output
    assert message in result.output and "Traceback" not in result.output


def test_summary_json_in_a_new_directory_is_written(tmp_path: Path, tiny_model: Path) -> None:
    summary = tmp_path / "new" / "dir" / "s.json"
    result = invoke(
        "run", FIXTURES / "foxglove_json.mcap", "-o", tmp_path / "o.mcap", "--model", tiny_model,
        "--summary-json", summary,
    )  # fmt: skip
    assert result.exit_code == 0 and json.loads(summary.read_text())["status"] == "ok"


# --- signals --------------------------------------------------------------------------------------------


HARNESS = """
import sys
from graspbag.cli.main import main
from graspbag.io import mcapwriter
from graspbag.model import checkpoint

stage, sys.argv = sys.argv[1], ["graspbag", *sys.argv[2:]]
if stage == "loading":  # says so once the signal handlers are in, then waits for stdin to close
    load = checkpoint.load_checkpoint
    def announcing(*args, **kwargs):
        print("harness: loading", flush=True)
        sys.stdin.read()
        return load(*args, **kwargs)
    checkpoint.load_checkpoint = announcing
else:  # says so once a few frames are written
    write, count = mcapwriter.McapOutput.write, [0]
    def counting(self, *args, **kwargs):
        write(self, *args, **kwargs)
        count[0] += 1
        if count[0] == 20:
            print("harness: writing", flush=True)
    mcapwriter.McapOutput.write = counting
main()
"""


def _start(tmp_path: Path, model: Path, stage: str = "writing") -> subprocess.Popen[str]:
    """``graspbag run`` on a long recording in a process that prints ``harness: STAGE`` when it gets
    there (the model loading, or frames being written); the test then signals it."""
    inp = hostile.raw_frames_mcap(tmp_path / "long.mcap", 400)
    args = [
        "run", str(inp), "-o", str(tmp_path / "out.mcap"), "--model", str(model), "--device", "cpu",
        "--batch-size", "1", "--summary-json", str(tmp_path / "s.json"),
    ]  # fmt: skip
    return subprocess.Popen(
        [sys.executable, "-c", HARNESS, stage, *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _reach(proc: subprocess.Popen[str], stage: str) -> None:
    """Reads the process's output until it says it reached ``stage`` (it fails if the process ends)."""
    assert proc.stdout is not None
    seen = []
    for line in proc.stdout:
        if line.strip() == f"harness: {stage}":
            return
        seen.append(line)
    raise AssertionError(f"the run ended before {stage}: {''.join(seen)}")


def test_sigterm_finishes_a_valid_output_marked_incomplete(tmp_path: Path, tiny_model: Path) -> None:
    proc = _start(tmp_path, tiny_model)
    _reach(proc, "writing")
    proc.send_signal(signal.SIGTERM)
    output, _ = proc.communicate(timeout=60)
    assert proc.returncode == 4, output
    assert "is valid and marked incomplete" in output and "Traceback" not in output
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["status"] == "interrupted" and s["complete"] is False
    assert s["frames_in"] == s["frames_ok"] + s["frames_failed"] > 0
    assert not list(tmp_path.glob("*.part"))
    with open_recording(tmp_path / "out.mcap") as rec:
        latency = [m for m in rec.messages(["/graspbag/latency"])]  # read through: the file is whole
        assert rec.stopped is None and rec.losses == []
    assert len(latency) == s["frames_ok"]


def test_a_second_signal_aborts_and_leaves_nothing(tmp_path: Path, tiny_model: Path) -> None:
    proc = _start(tmp_path, tiny_model)
    _reach(proc, "writing")
    proc.send_signal(signal.SIGINT)
    proc.send_signal(signal.SIGTERM)
    output, _ = proc.communicate(timeout=60)
    assert proc.returncode == 4, output
    assert "no output was written" in output and "valid and marked incomplete" not in output
    assert not (tmp_path / "out.mcap").exists() and not list(tmp_path.glob("*.part"))
    assert json.loads((tmp_path / "s.json").read_text())["status"] == "aborted"


def test_a_cancel_before_the_output_exists_writes_nothing(tmp_path: Path, tiny_model: Path) -> None:
    from graspbag.run.cancel import Cancel
    from graspbag.run.config import RunConfig
    from graspbag.run.pipeline import run

    cancel = Cancel()
    cancel.cancel()  # as a signal during start-up (model loading) does
    summary = run(
        RunConfig(FIXTURES / "foxglove_json.mcap", tmp_path / "o.mcap", checkpoint=tiny_model, device="cpu"),
        cancel=cancel,
    )
    assert summary.status == "aborted" and summary.output == "" and summary.exit_code == 4
    assert not list(tmp_path.iterdir())


def test_a_signal_during_start_up_claims_no_output(tmp_path: Path, tiny_model: Path) -> None:
    proc = _start(tmp_path, tiny_model, "loading")
    _reach(proc, "loading")
    proc.send_signal(signal.SIGINT)
    output, _ = proc.communicate(timeout=60)  # closes stdin: the model loads, and the run sees the signal
    assert proc.returncode == 4, output
    assert "no output was written" in output and "valid and marked incomplete" not in output
    assert "Traceback" not in output
    assert not (tmp_path / "out.mcap").exists() and not list(tmp_path.glob("*.part"))


def test_a_jpeg_damaged_mid_stream_is_processed_and_reported(tmp_path: Path, tiny_model: Path) -> None:
    """A damaged entropy-coded segment decodes (libjpeg recovers, the rest of the image grey): the frame
    is processed, and the summary says which frame had damaged data; an intact run has no warning."""
    rgb = cv2.resize(hostile.picture(3), (320, 240), interpolation=cv2.INTER_NEAREST)
    good = hostile.jpeg_bytes(rgb)
    bad = bytearray(good)
    bad[len(bad) // 2 : len(bad) // 2 + 16] = bytes(16)
    t0 = 1_700_000_000 * 10**9
    frames = [good, bytes(bad), good]
    messages = [("/cam", t0 + i, hostile.compressed_image(d, t0 + i)) for i, d in enumerate(frames)]
    inp = hostile.write_mcap(tmp_path / "in.mcap", {"/cam": "foxglove.CompressedImage"}, messages)
    result, s = graspbag_run(inp, tmp_path / "out.mcap", tiny_model)
    assert result.exit_code == 0, result.output
    assert (s["frames_ok"], s["frames_failed"]) == (3, 0)
    (warning,) = [w for w in s["warnings"] if "damaged JPEG data" in w]
    assert warning.startswith("1 frame(s)") and f"/cam @ {t0 + 1} ns" in warning
    clean = hostile.write_mcap(tmp_path / "clean.mcap", {"/cam": "foxglove.CompressedImage"}, messages[:1])
    _, s = graspbag_run(clean, tmp_path / "clean-out.mcap", tiny_model)
    assert not any("JPEG" in w for w in s["warnings"])
