"""Input messages graspbag cannot decode are error records, and their bytes go to MCAP attachments named
by topic and log time, never onto a channel the viewer would then fail to decode; an image topic named
like one of graspbag's outputs is processed too."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from graspbag.io.recordings import open_recording
from tests import hostile
from tests.helpers import channels_of, graspbag_run, viewer

T0, PERIOD = hostile.T0, hostile.PERIOD


def _mcap(
    path: Path, channels: list[tuple[str, str, str, str, bytes]], messages: list[tuple[int, int, bytes]]
) -> Path:
    """``channels``: (topic, message encoding, schema name, schema encoding, schema data); ``messages``:
    (channel index, log time, bytes)."""
    from mcap.writer import Writer

    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        ids = [
            w.register_channel(topic, enc, w.register_schema(name, s_enc, data) if s_enc else 0)
            for topic, enc, name, s_enc, data in channels
        ]
        for k, t, data in messages:
            w.add_message(ids[k], t, data, t)
        w.finish()
    return path


def _raw(seconds: int | None = None) -> tuple[tuple[str, str, str, str, bytes], Callable[[int], bytes]]:
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from graspbag.schemas import protobuf_schema

    channel = ("/cam", "protobuf", "foxglove.RawImage", "protobuf", protobuf_schema(RawImage))
    return channel, lambda i: hostile.raw_image(hostile.picture(i), T0 + i * PERIOD)


def _cdr_channel() -> tuple[str, str, str, str, bytes]:
    from rosbags.typesys import Stores, get_typestore

    text, _ = get_typestore(Stores.ROS2_HUMBLE).generate_msgdef("sensor_msgs/msg/Image", ros_version=2)
    return ("/cam", "cdr", "sensor_msgs/msg/Image", "ros2msg", text.encode())


def _cdr(i: int) -> bytes:
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    return bytes(ts.serialize_cdr(hostile.ros_image(ts, i, T0 + i * PERIOD), "sensor_msgs/msg/Image"))


def _json_channel() -> tuple[str, str, str, str, bytes]:
    return (
        "/cam",
        "json",
        "foxglove.RawImage",
        "jsonschema",
        json.dumps(hostile.RAW_IMAGE_JSON_SCHEMA).encode(),
    )


def _json_image(i: int, sec: int) -> bytes:
    import base64

    rgb = hostile.picture(i)
    h, w = rgb.shape[:2]
    doc = {
        "timestamp": {"sec": sec, "nsec": 0},
        "frame_id": "cam",
        "width": w,
        "height": h,
        "encoding": "rgb8",
        "step": w * 3,
        "data": base64.b64encode(rgb.tobytes()).decode(),
    }
    return json.dumps(doc).encode()


def _foxglove_with_seconds(seconds: int) -> bytes:
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    rgb = hostile.picture(1)
    h, w = rgb.shape[:2]
    m = RawImage(width=w, height=h, encoding="rgb8", step=w * 3, data=rgb.tobytes(), frame_id="cam")
    m.timestamp.seconds = seconds
    return bytes(m.SerializeToString())


def case_truncated_cdr(path: Path) -> tuple[Path, bytes]:
    bad = _cdr(1)[:40]
    return _mcap(
        path, [_cdr_channel()], [(0, T0, _cdr(0)), (0, T0 + PERIOD, bad), (0, T0 + 2 * PERIOD, _cdr(2))]
    ), bad


def case_short_protobuf(path: Path) -> tuple[Path, bytes]:
    channel, good = _raw()
    bad = good(1)[:25]
    return _mcap(
        path, [channel], [(0, T0, good(0)), (0, T0 + PERIOD, bad), (0, T0 + 2 * PERIOD, good(2))]
    ), bad


def case_stamp_minus_2_63(path: Path) -> tuple[Path, bytes]:
    channel, good = _raw()
    bad = _foxglove_with_seconds(-(2**63))
    return _mcap(
        path, [channel], [(0, T0, good(0)), (0, T0 + PERIOD, bad), (0, T0 + 2 * PERIOD, good(2))]
    ), bad


def case_json_stamp_1e20(path: Path) -> tuple[Path, bytes]:
    bad = _json_image(1, 10**20)
    messages = [
        (0, T0, _json_image(0, 1_700_000_000)),
        (0, T0 + PERIOD, bad),
        (0, T0 + 2 * PERIOD, _json_image(2, 1_700_000_001)),
    ]
    return _mcap(path, [_json_channel()], messages), bad


def case_broken_json(path: Path) -> tuple[Path, bytes]:
    bad = _json_image(1, 1_700_000_000)[:-7]
    messages = [
        (0, T0, _json_image(0, 1_700_000_000)),
        (0, T0 + PERIOD, bad),
        (0, T0 + 2 * PERIOD, _json_image(2, 1_700_000_001)),
    ]
    return _mcap(path, [_json_channel()], messages), bad


def case_garbage_schema(path: Path) -> tuple[Path, bytes]:
    """/cam's protobuf schema is garbage: none of its messages decode; /ok is fine."""
    channel, good = _raw()
    garbage = ("/cam", "protobuf", "foxglove.RawImage", "protobuf", b"\xff\x00garbage" * 8)
    ok = ("/ok", *channel[1:])
    bad = good(1)
    return _mcap(
        path, [garbage, ok], [(1, T0, good(0)), (0, T0 + PERIOD, bad), (1, T0 + 2 * PERIOD, good(2))]
    ), bad


CASES: dict[str, Callable[[Path], tuple[Path, bytes]]] = {
    "truncated_cdr": case_truncated_cdr,
    "short_protobuf": case_short_protobuf,
    "stamp_minus_2_63": case_stamp_minus_2_63,
    "json_stamp_1e20": case_json_stamp_1e20,
    "broken_json": case_broken_json,
    "garbage_schema": case_garbage_schema,
}


def _attachments(path: Path) -> dict[str, tuple[int, bytes]]:
    """The output's attachments as the mcap library reads them, checked against graspbag's reader."""
    from mcap.reader import make_reader

    with path.open("rb") as f:
        found = {a.name: (a.log_time, bytes(a.data)) for a in make_reader(f).iter_attachments()}
    with open_recording(path) as rec:
        ours = {a.name: (a.log_time_ns, rec.attachment_data(a)) for a in rec.attachments()}
    assert ours == found
    return found


def _errors(path: Path) -> list[dict[str, Any]]:
    from graspbag.io.outputs import FRAME_ERROR, records

    return [r for _, _, r in records(path, FRAME_ERROR)]


@pytest.mark.parametrize("case", sorted(CASES))
def test_an_undecodable_message_goes_to_an_attachment(case: str, tmp_path: Path, tiny_model: Path) -> None:
    src, bad = CASES[case](tmp_path / "in.mcap")
    out = tmp_path / "out.mcap"
    result, s = graspbag_run(src, out, tiny_model)
    assert result.exit_code == 3, result.output  # a frame failed: a damaged input, and every frame counted
    assert s["frames_in"] == 3 and s["frames_ok"] == 2 and s["frames_failed"] == 1, s
    [report] = viewer(out)  # every message of every channel decodes in the viewer
    assert report["undecodable"] == 0 and report["refused"] == {} and report["unpaired"] == 0, report
    [error] = _errors(out)
    name = f"{error['source_topic']}@{T0 + PERIOD}"
    assert error["log_time_ns"] == T0 + PERIOD and error["attachment"] == name
    assert _attachments(out) == {name: (T0 + PERIOD, bad)}  # the bytes as they came, nothing lost


def test_without_copies_nothing_is_attached(tmp_path: Path, tiny_model: Path) -> None:
    src, _ = case_short_protobuf(tmp_path / "in.mcap")
    out = tmp_path / "out.mcap"
    result, s = graspbag_run(src, out, tiny_model, "--no-copy-input")
    assert result.exit_code == 3 and s["frames_failed"] == 1
    assert _attachments(out) == {} and "attachment" not in _errors(out)[0]


def test_an_image_topic_named_like_an_output_is_processed(tmp_path: Path, tiny_model: Path) -> None:
    """An input camera on /graspbag/errors: every frame run and counted, the copy de-collided."""
    channel, good = _raw()
    src = _mcap(
        tmp_path / "in.mcap",
        [("/graspbag/errors", *channel[1:])],
        [(0, T0 + i * PERIOD, good(i)) for i in range(4)],
    )
    out = tmp_path / "out.mcap"
    result, s = graspbag_run(src, out, tiny_model)
    assert result.exit_code == 0, result.output
    assert s["frames_in"] == 4 and s["frames_ok"] == 4 and set(s["per_topic"]) == {"/graspbag/errors"}
    topics = {t for t, *_ in channels_of(out)}
    assert {"/input/graspbag/errors", "/graspbag/graspbag/errors/annotations"} <= topics
    [report] = viewer(out)
    assert report["undecodable"] == 0 and report["unpaired"] == 0, report
