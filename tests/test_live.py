"""``graspbag run --live``: a real viewer client (npm's @foxglove/ws-protocol FoxgloveClient over ws, as
Lichtblick connects) receives, per topic, what the output MCAP holds, each message decoded with the
viewer's rules; a viewer that never reads holds nothing back; fleets on the local executor serve every
recording on one server and the other executors refuse --live; bad addresses are usage errors before the
model loads."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.helpers import FIXTURES, ROOT, invoke, require_viewer

pytest.importorskip("foxglove", reason="needs foxglove-sdk: pip install 'graspbag[live]'")

CLIENT = ROOT / "tests" / "foxglove" / "live.mjs"
#: runs graspbag's CLI (and prints the process's peak memory, kB, last on stderr)
PEAK = (
    "import resource, runpy, sys\n"
    "sys.argv = ['graspbag', *sys.argv[1:]]\n"
    "try:\n    runpy.run_module('graspbag.cli.main', run_name='__main__')\n"
    "finally:\n    print('peak_kb', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)\n"
)


class Live:
    """``graspbag run ... --live 0`` in a process, and the address it serves on."""

    def __init__(self, *args: str | Path) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-c", PEAK, "run", *map(str, args), "--live", "0"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        assert self.proc.stderr is not None
        self.lines: list[str] = []
        deadline = time.monotonic() + 60
        self.address = ""
        while time.monotonic() < deadline:
            line = self.proc.stderr.readline()
            if not line:
                break
            self.lines.append(line)
            if line.startswith("live: ws://"):
                self.address = line.split()[1]
                break
        assert self.address, "".join(self.lines)

    def finish(self, timeout: float = 300) -> tuple[int, str, str]:
        out, err = self.proc.communicate(timeout=timeout)
        return self.proc.returncode, out, "".join(self.lines) + err


def client(address: str, *extra: str) -> subprocess.Popen[str]:
    require_viewer()
    return subprocess.Popen(
        ["node", str(CLIENT), address, *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def received(proc: subprocess.Popen[str]) -> dict[str, Any]:
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    result: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    return result


def counts(path: Path) -> Counter[str]:
    from mcap.reader import make_reader

    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    c: Counter[str] = Counter()
    for cid, n in summary.statistics.channel_message_counts.items():
        c[summary.channels[cid].topic] += n
    return c


@pytest.mark.parametrize("fixture", ["foxglove_protobuf.mcap", "ros1.bag"])
def test_a_viewer_receives_per_topic_what_the_output_holds(fixture: str, tmp_path: Path) -> None:
    out = tmp_path / "live.mcap"
    live = Live(FIXTURES / fixture, "-o", out, "--live-wait", "60", "--summary-json", tmp_path / "s.json")
    viewer = client(live.address)
    code, _, err = live.finish()
    assert code == 0, err
    seen = received(viewer)
    assert seen["protocol"] in ("foxglove.websocket.v1", "foxglove.sdk.v1") and seen["server"] == "graspbag"
    assert seen["refused"] == [], seen["refused"]
    assert seen["parameters"] >= 1  # the server answered the player's getParameters
    got = {t: v["received"] for t, v in seen["topics"].items() if v["received"]}
    assert got == dict(counts(out)), (got, counts(out))
    for topic, v in seen["topics"].items():
        assert v["decoded"] == v["received"], (topic, v["failures"])
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["live"]["clients"] == 1 and summary["live"]["address"] == live.address
    assert "live: served 1 client(s)" in err
    # The same output without --live: the same channels and messages per topic.
    plain = invoke("run", FIXTURES / fixture, "-o", tmp_path / "plain.mcap")
    assert plain.exit_code == 0, plain.output
    assert counts(tmp_path / "plain.mcap") == counts(out)


def test_a_local_fleet_serves_every_recording_on_one_server(tmp_path: Path) -> None:
    inputs = tmp_path / "in"
    inputs.mkdir()
    for name in ("foxglove_protobuf.mcap", "foxglove_json.mcap"):
        (inputs / name).write_bytes((FIXTURES / name).read_bytes())
    live = Live(inputs, "-o", tmp_path / "out", "--live-wait", "60")
    viewer = client(live.address)
    code, _, err = live.finish()
    assert code == 0, err
    seen = received(viewer)
    want: Counter[str] = Counter()
    for output in sorted((tmp_path / "out").rglob("*.mcap")):
        want += counts(output)
    assert {t: v["received"] for t, v in seen["topics"].items() if v["received"]} == dict(want)
    assert "live: served 1 client(s)" in err


def test_a_new_channel_waits_for_the_clients_that_surely_want_it() -> None:
    """A later recording's channel of a topic already served (another encoding), or any new channel
    where a client has subscribed to every one so far, is held until those clients subscribe to it,
    however slow they are within TOPIC_SETTLE_S (their subscriptions made as a slow viewer's would
    arrive); a client that wants only some topics, or that left, costs a new channel the short wait."""
    import threading

    from graspbag.run.live import TOPIC_SETTLE_S, LiveView

    live = LiveView("127.0.0.1", 0)
    advertised = live._new_channel

    def slowly(client: int, topic: str, *key: Any) -> tuple[Any, float]:
        """A new channel, ``client`` asking for each advertisement of it 1.5 s after it was made (a
        viewer that far behind; the channel may have been advertised anew by then); the channel, and
        how long it was held."""
        asks: list[threading.Timer] = []

        def new_channel(key: Any) -> Any:
            ch = advertised(key)
            asks.append(threading.Timer(1.5, live._subscribe, (client, ch.id(), True)))
            asks[-1].start()
            return ch

        live._new_channel = new_channel  # type: ignore[method-assign]
        t0 = time.monotonic()
        try:
            got = live.channel(topic, *key)
        finally:
            live._new_channel = advertised  # type: ignore[method-assign]
        took = time.monotonic() - t0
        for ask in asks:
            ask.cancel()
        return got, took

    try:
        schema = b'{"type": "object", "properties": {}}'
        first = live.channel("/cam", "json", "Image", "jsonschema", schema)
        live._subscribe(7, first.id(), True)  # a viewer showing /cam
        second, took = slowly(7, "/cam", "protobuf", "foxglove.CompressedImage", "protobuf", b"")
        assert 7 in live._subscribed[second.id()] and 1.4 < took < TOPIC_SETTLE_S, took
        # 7 has every channel so far: a new topic waits for it too
        third, took = slowly(7, "/labels", "json", "Labels", "jsonschema", schema)
        assert 7 in live._subscribed[third.id()] and 1.4 < took < TOPIC_SETTLE_S, took
        live._subscribe(7, third.id(), False)  # now 7 wants /cam only: other topics are not held for it
        t0 = time.monotonic()
        live.channel("/latency", "json", "Latency", "jsonschema", schema)
        assert time.monotonic() - t0 < TOPIC_SETTLE_S  # the long wait would be SETTLE_S + TOPIC_SETTLE_S
        for ch in (first, second):  # the viewer left (the SDK unsubscribes it)
            live._subscribe(7, ch.id(), False)
        t0 = time.monotonic()
        live.channel("/cam", "cdr", "sensor_msgs/msg/CompressedImage", "ros2msg", b"")
        assert time.monotonic() - t0 < TOPIC_SETTLE_S  # the short wait for a known client only
    finally:
        live.close()


def test_a_channel_whose_subscriptions_are_refused_is_advertised_until_one_is_taken() -> None:
    """foxglove-sdk sends the advertisement before it records the channel as advertised to the client,
    so a viewer that subscribes at once can be refused ("Unknown channel ID", seen on a loaded machine
    for one new channel in a few, twice in a row too) and does not ask again: a channel a client that
    surely wants it has not taken is advertised anew until one advertisement is taken. Here the first
    two are refused (the subscriptions never reach the server's listener); the third is taken at once."""
    import threading

    from graspbag.run.live import TOPIC_SETTLE_S, LiveView

    live = LiveView("127.0.0.1", 0)
    advertised = live._new_channel
    made: list[Any] = []

    def new_channel(key: Any) -> Any:
        ch = advertised(key)
        made.append(ch)
        if len(made) == 3:
            threading.Timer(0.05, live._subscribe, (7, ch.id(), True)).start()
        return ch

    try:
        schema = b'{"type": "object", "properties": {}}'
        first = live.channel("/cam", "json", "Image", "jsonschema", schema)
        live._subscribe(7, first.id(), True)  # a viewer of every channel so far
        live._new_channel = new_channel  # type: ignore[method-assign]
        t0 = time.monotonic()
        got = live.channel("/labels", "json", "Labels", "jsonschema", schema)
        took = time.monotonic() - t0
        assert got.id() == made[2].id() and 7 in live._subscribed[got.id()], (
            got.id(),
            [c.id() for c in made],
        )
        assert took < TOPIC_SETTLE_S, took
        assert live.channel("/labels", "json", "Labels", "jsonschema", schema) is got  # kept
    finally:
        live.close()


def test_the_wait_ends_when_a_plain_client_connects(tmp_path: Path) -> None:
    """A client that never asks for parameters (it only subscribes, to channels as they are advertised,
    and they are advertised once reading starts) is counted when it connects: the run does not wait out
    --live-wait, and the client gets every message."""
    out = tmp_path / "live.mcap"
    s, seen, _ = _one_client(out, "120", "--no-parameters")
    assert seen["parameters"] == 0
    assert {t: v["received"] for t, v in seen["topics"].items() if v["received"]} == dict(counts(out))
    assert s["waited_s"] < 60 and s["clients"] == 1 and s["connections_peak"] >= 1, s


def test_a_client_that_leaves_before_the_first_message_did_not_watch(tmp_path: Path) -> None:
    """Not counted as a client that watched the run (nor, when it was gone before the wait looked, as
    one that ended the wait: the run waits for a viewer)."""
    s, _, err = _one_client(tmp_path / "o.mcap", "3", "--leave")
    assert s["waited_s"] <= 4 and s["clients"] == 0, s
    assert "live: served 0 client(s)" in err


def _one_client(out: Path, wait_s: str, mode: str) -> tuple[dict[str, Any], dict[str, Any], str]:
    """A run of the protobuf fixture served live with one client of ``mode``: the summary's live record,
    what the client saw, the run's stderr."""
    summary = out.with_suffix(".summary.json")
    live = Live(
        FIXTURES / "foxglove_protobuf.mcap", "-o", out, "--live-wait", wait_s, "--summary-json", summary
    )
    viewer = client(live.address, mode)
    code, _, err = live.finish()
    assert code == 0, err
    seen = received(viewer)
    return json.loads(summary.read_text())["live"], seen, err


def _raw_recording(path: Path, frames: int, width: int = 1280, height: int = 960) -> int:
    """Large raw RGB frames (foxglove.RawImage); returns the bytes of image data written."""
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    from graspbag.io.mcapwriter import McapOutput

    rng = np.random.default_rng(3)
    base = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    total = 0
    with McapOutput(path, force=True) as out:
        ch = out.protobuf_channel("/cam/raw", RawImage)
        for i in range(frames):
            t = 1_700_000_000 * 10**9 + i * 50_000_000
            msg = RawImage(width=width, height=height, encoding="rgb8", step=3 * width, frame_id="cam")
            msg.timestamp.FromNanoseconds(t)
            msg.data = np.roll(base, i, axis=1).tobytes()
            total += len(msg.data)
            out.write_proto(ch, t, msg)
    return total


def test_a_viewer_that_never_reads_holds_nothing_back(tmp_path: Path) -> None:
    """The drop policy end to end: with a stalled viewer (--live-backlog 4) the run finishes every frame,
    and writes what it writes without one. (Its memory is measured where it can be: the next test; the
    whole run's peak moves by hundreds of MB between two runs of the same command.)"""
    rec = tmp_path / "big.mcap"
    _raw_recording(rec, 40)
    plain = invoke("run", rec, "-o", tmp_path / "plain.mcap", "--heatmaps", "none")
    assert plain.exit_code == 0, plain.output
    live = Live(
        rec, "-o", tmp_path / "live.mcap", "--heatmaps", "none", "--live-wait", "60", "--live-backlog", "4"
    )
    stalled = client(live.address, "--stall", "/cam/raw")  # subscribed to the large images, then stalls
    code, out, err = live.finish()
    stalled.kill()
    stalled.communicate()
    assert code == 0, err
    assert "40 frames ok, 0 failed of 40" in out, out
    assert "live: served 1 client(s)" in err
    assert counts(tmp_path / "live.mcap") == counts(tmp_path / "plain.mcap")


def _rss_bytes() -> int:
    return int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.mark.skipif(
    not Path("/proc/self/statm").exists(), reason="reads the resident size from /proc (Linux)"
)
def test_a_stalled_viewer_holds_the_backlog_only() -> None:
    """A viewer that stops reading: the server keeps at most its backlog of messages for it (and what
    the sockets hold), however many are published (that publishing never waits for it: the test above,
    whose run finishes). 100 messages of 3.7 MB, each distinct, would be 370 MB if they were kept."""
    from graspbag.run.live import LiveView

    live = LiveView("127.0.0.1", 0, backlog=4)
    stalled = client(live.address, "--stall", "/cam/raw")
    try:
        assert live.wait_for_client(60)
        ch = live.channel("/cam/raw", "json", "Blob", "jsonschema", b'{"type": "object"}')
        assert live._subscribed.get(ch.id()), "the viewer did not subscribe"
        size, count = 3_686_400, 100
        before = _rss_bytes()
        for i in range(count):
            live.publish(ch, 1_700_000_000 * 10**9 + i, b'{"d": "' + bytes([65 + i % 26]) * size + b'"}')
        time.sleep(1.0)  # the server's sender has taken what it will take
        grown = _rss_bytes() - before
        assert grown < 0.15 * size * count, f"{grown / 2**20:.0f} MB held after {count} messages"
    finally:
        live.close()
        stalled.kill()
        stalled.communicate()


@pytest.mark.parametrize(
    ("address", "says"),
    [
        ("abc", "expected [HOST:]PORT"),
        ("70000", "expected [HOST:]PORT"),
        ("127.0.0.1:", "expected [HOST:]PORT"),
        ("192.0.2.1:8765", "is not an address of this machine"),
        ("nonexistent.invalid:8765", "cannot resolve host"),
        ("IN_USE", "Address already in use"),
    ],
)
def test_a_bad_address_is_a_usage_error_before_the_model_loads(
    address: str, says: str, tmp_path: Path
) -> None:
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")  # loading it would fail: the address is refused first
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        if address == "IN_USE":
            address = f"127.0.0.1:{busy.getsockname()[1]}"
        result = invoke(
            "run", FIXTURES / "ros1.bag", "-o", tmp_path / "o.mcap", "--model", junk, "--live", address
        )
    assert result.exit_code == 2, result.output
    assert says in result.output and "not a graspbag checkpoint" not in result.output
    assert not (tmp_path / "o.mcap").exists()


def test_live_options_that_cannot_work_are_usage_errors(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    wait = invoke("run", FIXTURES / "ros1.bag", "-o", tmp_path / "o.mcap", "--live-wait", "5")
    assert wait.exit_code == 2 and "--live-wait and --live-backlog are for --live" in wait.output
    fleet = invoke("run", FIXTURES / "ros1.bag", FIXTURES / "foxglove_json.mcap", "-o", tmp_path / "out",
                   "--workers", "2", "--live", "0")  # fmt: skip
    assert fleet.exit_code == 2 and "--live serves from this process" in fleet.output
    monkeypatch.setitem(sys.modules, "foxglove", None)  # the extra not installed
    missing = invoke("run", FIXTURES / "ros1.bag", "-o", tmp_path / "o.mcap", "--live", "0")
    assert missing.exit_code == 2 and "pip install 'graspbag[live]'" in missing.output
    assert not (tmp_path / "o.mcap").exists()
