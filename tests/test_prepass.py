"""Every byte of an input goes through one reader (graspbag.io's container readers): the passes before
the first frame (image topics, metadata, labels, copies) are bounded by the same inflation limit and
damage accounting as the frames, and a cancel ends any of them at once."""

from __future__ import annotations

import json
import signal
import struct
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import pytest

from graspbag.errors import Interrupted
from graspbag.io.recordings import open_recording
from tests import hostile
from tests.helpers import FIXTURES, graspbag_run, invoke

ZEROS = "a record of opcode 0x00 inside the chunk"


@pytest.mark.parametrize(
    ("zeros", "reason"),
    [(200 * 2**20, ZEROS), (512 * 2**20, "over the 268435456-byte limit")],
    ids=["under-the-limit", "over-the-limit"],
)
def test_a_chunk_of_zeros_is_damage_found_without_inflating_it(
    tmp_path: Path, zeros: int, reason: str
) -> None:
    """The zeros read as records of opcode 0 and length 0, over and over: damage from the chunk's first
    bytes (or its declared size), the intact chunks either side read, nothing inflated."""
    path = hostile.frames_around_a_zero_chunk_mcap(tmp_path / "zeros.mcap", zeros)
    assert path.stat().st_size < 32_000  # a few kB on disk
    tracemalloc.start()
    try:
        with open_recording(path) as rec:
            (stats,) = rec.topics()
            assert (stats.channel.topic, stats.count) == ("/cam", 6)
            assert len(list(rec.messages())) == 6
            assert rec.metadata() == {} and rec.attachments() == []
            (loss,) = rec.losses
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert reason in loss.reason and loss.start_ns == hostile.T0 + 3 * hostile.PERIOD
    assert peak < 16 * 2**20, f"{peak} bytes allocated: the chunk was inflated"


def test_run_on_a_chunk_of_zeros_reads_around_it(tmp_path: Path, tiny_model: Path) -> None:
    """The file that hung ``graspbag run`` (the mcap library's reader walked the zeros in a pre-pass,
    outside graspbag's bounds): a subprocess, so that a hang fails the test instead of stalling it."""
    path = hostile.frames_around_a_zero_chunk_mcap(tmp_path / "zeros.mcap", 512 * 2**20)
    args = ["run", str(path), "-o", str(tmp_path / "out.mcap"), "--model", str(tiny_model)]
    done = subprocess.run(
        [sys.executable, "-m", "graspbag.cli.main", *args, "--device", "cpu", "--summary-json",
         str(tmp_path / "s.json")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 3, done.stderr
    s = json.loads((tmp_path / "s.json").read_text())
    assert (s["frames_in"], s["frames_ok"]) == (6, 6)
    assert "over the 268435456-byte limit" in s["damage"][0]["reason"]


def test_metadata_comes_from_the_summary_index_or_the_scan_alike(tmp_path: Path, tiny_model: Path) -> None:
    """An output's metadata records read through its summary's index, and the same records read from
    the data section when the summary is gone (the file cut before it): one reader, two ways in."""
    out = tmp_path / "out.mcap"
    result, _ = graspbag_run(FIXTURES / "foxglove_json.mcap", out, tiny_model)
    assert result.exit_code == 0, result.output
    with open_recording(out) as rec:
        indexed = rec.metadata()
    assert {"graspbag.run", "graspbag.overlays", "graspbag.summary"} <= set(indexed)
    from mcap.reader import make_reader  # the library's own reader, as the outside reference

    with out.open("rb") as f:
        assert indexed == {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    data = out.read_bytes()
    (summary_start,) = struct.unpack_from("<Q", data, len(data) - 8 - 29 + 9)  # the Footer's first field
    assert summary_start > 0
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:summary_start])
    with open_recording(cut) as rec:
        rec.topics()  # the one scan: the metadata records are picked up on the way
        assert rec.metadata() == indexed
    for path in (out, cut):  # info lists them, either way
        report = json.loads(invoke("info", path, "--json").output.splitlines()[0])
        assert report["metadata"] == sorted(indexed) and report["attachments"] == 0


def test_an_output_fed_back_in_keeps_its_heatmaps_out_without_a_summary(
    tmp_path: Path, tiny_model: Path
) -> None:
    """graspbag's own heatmaps are not inputs: known from the ``graspbag.run`` metadata, which a file
    without a summary gives from its data section (the pass that counts its topics)."""
    out = tmp_path / "out.mcap"
    assert graspbag_run(FIXTURES / "foxglove_json.mcap", out, tiny_model)[0].exit_code == 0
    from graspbag.run.inputs import image_topics

    with open_recording(out) as rec:
        indexed = image_topics(rec, ())
    assert indexed and not any(t.startswith("/graspbag") for t in indexed)


# --- cancel ------------------------------------------------------------------------------------------


class _After:
    """A cancel token that turns on after ``n`` looks."""

    def __init__(self, n: int) -> None:
        self.n, self.looks = n, 0

    @property
    def cancelled(self) -> bool:
        self.looks += 1
        return self.looks > self.n


@pytest.mark.parametrize("fixture", ["foxglove_protobuf.mcap", "ros1.bag", "ros2_sqlite3", "ros2_mcap"])
def test_every_container_reader_stops_on_a_cancel(fixture: str) -> None:
    with (
        open_recording(FIXTURES / fixture, cancel=_After(3)) as rec,
        pytest.raises(Interrupted, match="interrupted while reading"),
    ):
        for _ in range(3):  # the topics, then whole passes until the token turns
            rec.topics()
            list(rec.messages())


HARNESS = """
import signal, sys, time
from graspbag.cli.main import main
from graspbag.io import mcapscan

# Ctrl-C as a terminal delivers it: a shell's background job (pytest under nohup ... &) starts with
# SIGINT ignored, which Python and graspbag rightly leave so
signal.signal(signal.SIGINT, signal.default_int_handler)

step, said = mcapscan.McapScan._step, []
def slow(self, *args, **kwargs):  # a pre-pass that takes long: 20 ms a record
    if not said:
        said.append(print("harness: reading", flush=True))
    time.sleep(0.02)
    return step(self, *args, **kwargs)
mcapscan.McapScan._step = slow
sys.argv = ["graspbag", *sys.argv[1:]]
main()
"""


def _unindexed(path: Path, frames: int) -> Path:
    """Frames one to a chunk, with no statistics: the topics are counted by a pass over the data."""
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from graspbag.schemas import protobuf_schema
    from mcap.writer import IndexType, Writer

    with path.open("wb") as f:
        w = Writer(
            f, chunk_size=64, index_types=IndexType.NONE, use_statistics=False, use_summary_offsets=False
        )
        w.start()
        schema = w.register_schema("foxglove.RawImage", "protobuf", protobuf_schema(RawImage))
        channel = w.register_channel("/cam", "protobuf", schema)
        for i in range(frames):
            t = hostile.T0 + i * hostile.PERIOD
            w.add_message(
                channel, log_time=t, publish_time=t, data=hostile.raw_image(hostile.picture(i, 16, 12), t)
            )
        w.finish()
    return path


@pytest.mark.parametrize(
    ("command", "code", "said"),
    [
        (["run", "--device", "cpu"], 4, "no output was written"),
        (["info"], 4, "stopped, no file left half-written"),
        (["evaluate"], 4, "stopped, no file left half-written"),
    ],
    ids=["run", "info", "evaluate-output"],
)
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_during_a_prepass_ends_the_command_within_2_s(
    tmp_path: Path, tiny_model: Path, command: list[str], code: int, said: str, sig: signal.Signals
) -> None:
    """A pass over the input before the first frame (here the one that counts the topics of a file
    without statistics, slowed to 20 ms a record) sees the signal at its next record."""
    inp = _unindexed(tmp_path / "in.mcap", 500)
    args = [command[0], str(inp), *command[1:]]
    if command[0] == "run":
        args += ["-o", str(tmp_path / "out.mcap"), "--model", str(tiny_model)]
    proc = subprocess.Popen(
        [sys.executable, "-c", HARNESS, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "harness: reading"
    proc.send_signal(sig)
    t0 = time.monotonic()
    output, _ = proc.communicate(timeout=60)
    took = time.monotonic() - t0
    assert proc.returncode == code, output
    assert took < 2.0, f"{took:.1f} s after the signal"
    assert said in output and "Traceback" not in output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.mcap"]  # nothing left behind


def test_the_summary_reader_agrees_with_the_mcap_library(tmp_path: Path, tiny_model: Path) -> None:
    """graspbag's own summary reader (the mcap library's readers are never handed an input) reads what
    the library reads from an intact summary, and nothing from one whose CRC fails."""
    from mcap.reader import make_reader

    from graspbag.io.mcapsummary import read_summary

    out = tmp_path / "out.mcap"
    assert graspbag_run(FIXTURES / "foxglove_json.mcap", out, tiny_model)[0].exit_code == 0
    ours = read_summary(out)
    with out.open("rb") as f:
        theirs = make_reader(f).get_summary()
    assert ours is not None and theirs is not None and theirs.statistics is not None
    assert {c.id: c.topic for c in ours.channels.values()} == {
        c.id: c.topic for c in theirs.channels.values()
    }
    assert ours.statistics.message_count == theirs.statistics.message_count
    assert ours.statistics.channel_message_counts == theirs.statistics.channel_message_counts
    assert [m.name for m in ours.metadata_indexes] == [m.name for m in theirs.metadata_indexes]
    data = bytearray(out.read_bytes())
    (start,) = struct.unpack_from("<Q", data, len(data) - 8 - 29 + 9)
    data[start + 20] ^= 0xFF  # inside the summary section: its CRC no longer matches
    damaged = tmp_path / "damaged-summary.mcap"
    damaged.write_bytes(bytes(data))
    assert read_summary(damaged) is None
    with open_recording(damaged) as rec:  # the data section is read instead: nothing lost
        assert sum(s.count for s in rec.topics()) == theirs.statistics.message_count
