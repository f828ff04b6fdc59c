"""Control files for the viewer check: one small MCAP per rule where the check must agree with the viewer.

Each file has one known property; ``controls/expected.json`` says whether the viewer (Lichtblick's
``parseChannel`` and MCAP player) accepts it, and for a refusal a phrase of the viewer's error. Regenerate
with ``python tests/foxglove/make_controls.py`` (the files are committed so the check is tested without
Python writing them first).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from mcap.writer import Writer

HERE = Path(__file__).resolve().parent / "controls"
T0 = 1_700_000_000 * 10**9


def _writer(path: Path, **kwargs: Any) -> tuple[Writer, IO[bytes]]:
    f = path.open("wb")
    w = Writer(f, **kwargs)
    w.start()
    return w, f


def _raw_image_bytes(seconds: int) -> bytes:
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    m = RawImage(width=2, height=1, encoding="rgb8", step=6, data=bytes(6), frame_id="cam")
    m.timestamp.seconds, m.timestamp.nanos = seconds, 5
    return bytes(m.SerializeToString())


def _raw_image_schema() -> bytes:
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from graspbag.schemas import protobuf_schema

    return bytes(protobuf_schema(RawImage))


def protobuf_short_name(path: Path) -> None:
    w, f = _writer(path)
    ch = w.register_channel(
        "/cam", "protobuf", w.register_schema("RawImage", "protobuf", _raw_image_schema())
    )
    w.add_message(ch, T0, _raw_image_bytes(1), T0)
    w.finish()
    f.close()


def json_bad_base64(path: Path) -> None:
    schema = {"type": "object", "properties": {"data": {"type": "string", "contentEncoding": "base64"}}}
    w, f = _writer(path)
    ch = w.register_channel(
        "/blob", "json", w.register_schema("Blob", "jsonschema", json.dumps(schema).encode())
    )
    w.add_message(ch, T0, json.dumps({"data": "not base64!"}).encode(), T0)
    w.finish()
    f.close()


def _empty_ros_schema(encoding: str, message_encoding: str) -> Callable[[Path], None]:
    def make(path: Path) -> None:
        w, f = _writer(path)
        ch = w.register_channel(
            "/image", message_encoding, w.register_schema("sensor_msgs/msg/Image", encoding, b"")
        )
        w.add_message(ch, T0, b"\x00\x01\x00\x00" + bytes(32), T0)
        w.finish()
        f.close()

    return make


def protobuf_repeated_bytes(path: Path) -> None:
    from google.protobuf import descriptor_pb2

    fd = descriptor_pb2.FileDescriptorProto(name="blobs.proto", package="test", syntax="proto3")
    msg = fd.message_type.add(name="Blobs")
    msg.field.add(
        name="parts",
        number=1,
        type=descriptor_pb2.FieldDescriptorProto.TYPE_BYTES,
        label=descriptor_pb2.FieldDescriptorProto.LABEL_REPEATED,
    )
    data = descriptor_pb2.FileDescriptorSet(file=[fd]).SerializeToString()
    w, f = _writer(path)
    ch = w.register_channel("/blobs", "protobuf", w.register_schema("test.Blobs", "protobuf", data))
    w.add_message(ch, T0, b"\x0a\x02ab\x0a\x01c", T0)  # parts = ["ab", "c"]
    w.finish()
    f.close()


def protobuf_timestamp_beyond_2_53(path: Path) -> None:
    w, f = _writer(path)
    ch = w.register_channel(
        "/cam", "protobuf", w.register_schema("foxglove.RawImage", "protobuf", _raw_image_schema())
    )
    w.add_message(ch, T0, _raw_image_bytes(2**53), T0)
    w.finish()
    f.close()


def two_schemas_on_one_topic(path: Path) -> None:
    w, f = _writer(path)
    fox = w.register_channel(
        "/cam", "protobuf", w.register_schema("foxglove.RawImage", "protobuf", _raw_image_schema())
    )
    schema = {"type": "object", "properties": {"frame": {"type": "integer"}}}
    js = w.register_channel(
        "/cam", "json", w.register_schema("Note", "jsonschema", json.dumps(schema).encode())
    )
    w.add_message(fox, T0, _raw_image_bytes(1), T0)
    w.add_message(js, T0 + 1, b'{"frame": 1}', T0 + 1)
    w.finish()
    f.close()


def json_without_schema(path: Path) -> None:
    w, f = _writer(path)
    ch = w.register_channel("/notes", "json", 0)
    w.add_message(ch, T0, b'{"text": "no schema"}', T0)
    w.finish()
    f.close()


def json_schema_without_properties(path: Path) -> None:
    w, f = _writer(path)
    ch = w.register_channel("/notes", "json", w.register_schema("Note", "jsonschema", b'{"type": "object"}'))
    w.add_message(ch, T0, b'{"text": "anything"}', T0)
    w.finish()
    f.close()


def ros2idl_cdr(path: Path) -> None:
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    idl = (
        "================================================================================\n"
        "IDL: std_msgs/msg/String\n"
        "module std_msgs {\n  module msg {\n    struct String {\n      string data;\n    };\n  };\n};\n"
    )
    w, f = _writer(path)
    ch = w.register_channel(
        "/chatter", "cdr", w.register_schema("std_msgs/msg/String", "ros2idl", idl.encode())
    )
    msg = ts.types["std_msgs/msg/String"](data="hello")
    w.add_message(ch, T0, bytes(ts.serialize_cdr(msg, "std_msgs/msg/String")), T0)
    w.finish()
    f.close()


def _images(w: Writer) -> None:
    ch = w.register_channel(
        "/cam", "protobuf", w.register_schema("foxglove.RawImage", "protobuf", _raw_image_schema())
    )
    for i in range(3):
        w.add_message(ch, T0 + i, _raw_image_bytes(1 + i), T0 + i)


def unindexed(path: Path) -> None:
    from mcap.writer import IndexType

    w, f = _writer(
        path,
        use_summary_offsets=False,
        use_statistics=False,
        repeat_channels=False,
        repeat_schemas=False,
        index_types=IndexType.NONE,
    )
    _images(w)
    w.finish()
    f.close()


def no_chunk_index(path: Path) -> None:
    from mcap.writer import IndexType

    w, f = _writer(path, index_types=IndexType.NONE)
    _images(w)
    w.finish()
    f.close()


CONTROLS: dict[str, Callable[[Path], None]] = {
    "protobuf_short_name.mcap": protobuf_short_name,
    "json_bad_base64.mcap": json_bad_base64,
    "ros2msg_empty_schema.mcap": _empty_ros_schema("ros2msg", "cdr"),
    "ros1msg_empty_schema.mcap": _empty_ros_schema("ros1msg", "ros1"),
    "protobuf_repeated_bytes.mcap": protobuf_repeated_bytes,
    "protobuf_timestamp_beyond_2_53.mcap": protobuf_timestamp_beyond_2_53,
    "two_schemas_on_one_topic.mcap": two_schemas_on_one_topic,
    "json_without_schema.mcap": json_without_schema,
    "json_schema_without_properties.mcap": json_schema_without_properties,
    "ros2idl_cdr.mcap": ros2idl_cdr,
    "unindexed.mcap": unindexed,
    "no_chunk_index.mcap": no_chunk_index,
}


def make_all(out: Path = HERE) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    for name, make in CONTROLS.items():
        make(out / name)
    return [out / name for name in CONTROLS]


if __name__ == "__main__":
    for p in make_all():
        print(p, p.stat().st_size)
