"""Copied input channels open in Foxglove too: a JSON image channel whose schema has no ``properties``
object (Foxglove refuses it; Lichtblick accepts it) gets the type's standard schema on the copy, its
messages byte for byte; a JSON type graspbag does not know keeps its schema and the summary says so."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import cv2
import numpy as np

from graspbag.io.recordings import open_recording
from tests.helpers import graspbag_run, viewer

T0, PERIOD = 1_700_000_000 * 10**9, 100_000_000


def _json_images(path: Path, frames: int, schema: bytes) -> list[bytes]:
    from mcap.writer import Writer

    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[10:30, 20:40] = (200, 60, 40)
    jpeg = base64.b64encode(cv2.imencode(".jpg", rgb)[1].tobytes()).decode()
    sent = []
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        image = w.register_channel(
            "/cam", "json", w.register_schema("foxglove.CompressedImage", "jsonschema", schema)
        )
        note = w.register_channel(
            "/note", "json", w.register_schema("Note", "jsonschema", b'{"type": "object"}')
        )
        for i in range(frames):
            t = T0 + i * PERIOD
            stamp = {"sec": t // 10**9, "nsec": t % 10**9}
            data = json.dumps(
                {"timestamp": stamp, "frame_id": "cam", "format": "jpeg", "data": jpeg}
            ).encode()
            sent.append(data)
            w.add_message(image, log_time=t, publish_time=t, data=data)
            w.add_message(note, log_time=t, publish_time=t, data=b'{"frame": 1}')
        w.finish()
    return sent


def test_a_schema_without_properties_gets_the_standard_one(tmp_path: Path, tiny_model: Path) -> None:
    src, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    sent = _json_images(src, 3, b'{"type": "object", "title": "foxglove.CompressedImage"}')
    result, summary = graspbag_run(src, out, tiny_model, "--copy", "all")
    assert result.exit_code == 0, result.output
    from mcap.reader import make_reader

    with out.open("rb") as f:
        reader = make_reader(f)
        info = reader.get_summary()
        assert info is not None
        schemas = {c.topic: info.schemas[c.schema_id] for c in info.channels.values()}
        copied = [m.data for _, c, m in reader.iter_messages(topics=["/cam"])]
    standard = json.loads(schemas["/cam"].data)
    assert schemas["/cam"].name == "foxglove.CompressedImage" and set(standard["properties"]) >= {
        "data",
        "format",
    }
    assert copied == sent  # the messages byte for byte
    assert schemas["/note"].data == b'{"type": "object"}'  # unknown type: kept as it was
    warnings = "\n".join(summary["warnings"])
    assert (
        "/cam: the input's JSON Schema has no properties object" in warnings and "standard schema" in warnings
    )
    assert "/note:" in warnings and "Foxglove will refuse the copy" in warnings
    viewer(out)


def test_a_schema_with_properties_is_kept(tmp_path: Path, tiny_model: Path) -> None:
    src, out = tmp_path / "in.mcap", tmp_path / "out.mcap"
    own = json.dumps({"type": "object", "properties": {"data": {"type": "string"}}}).encode()
    _json_images(src, 2, own)
    result, summary = graspbag_run(src, out, tiny_model)
    assert result.exit_code == 0, result.output
    with open_recording(out) as rec:
        [cam] = [s.channel for s in rec.topics() if s.channel.topic == "/cam"]
    assert cam.schema_data == own and not summary["warnings"]
