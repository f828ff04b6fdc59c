"""Seeded, small damaged and hostile recordings for the tests, written by the real libraries."""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

T0 = 1_700_000_000 * 10**9
PERIOD = 50_000_000

RAW_IMAGE_JSON_SCHEMA = {
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
        },
        "frame_id": {"type": "string"},
        "width": {"type": "integer"},
        "height": {"type": "integer"},
        "encoding": {"type": "string"},
        "step": {"type": "integer"},
        "data": {"type": "string", "contentEncoding": "base64"},
    },
}  #: foxglove.RawImage as JSON, in the viewer's subset


def picture(i: int, w: int = 64, h: int = 48) -> np.ndarray:
    rng = np.random.default_rng(i)
    rgb = (rng.random((h, w, 3)) * 255).astype(np.uint8)
    cv2.rectangle(rgb, (10 + i % 20, 10), (40, 30), (200, 40, 40), -1)
    return rgb


def jpeg_bytes(rgb: np.ndarray) -> bytes:
    return bytes(cv2.imencode(".jpg", rgb[:, :, ::-1])[1].tobytes())


def png_bytes(rgb: np.ndarray) -> bytes:
    return bytes(cv2.imencode(".png", rgb[:, :, ::-1])[1].tobytes())


def raw_image(rgb: np.ndarray, stamp_ns: int, frame_id: str = "cam") -> bytes:
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    h, w = rgb.shape[:2]
    m = RawImage(width=w, height=h, encoding="rgb8", step=w * 3, data=rgb.tobytes(), frame_id=frame_id)
    m.timestamp.seconds, m.timestamp.nanos = divmod(stamp_ns, 10**9)
    return bytes(m.SerializeToString())


def compressed_image(data: bytes, stamp_ns: int, fmt: str = "jpeg") -> bytes:
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    m = CompressedImage(data=data, format=fmt, frame_id="cam")
    m.timestamp.seconds, m.timestamp.nanos = divmod(stamp_ns, 10**9)
    return bytes(m.SerializeToString())


def write_mcap(
    path: Path,
    channels: dict[str, str],
    messages: Iterable[tuple[str, int, bytes]],
    chunk_size: int = 1 << 20,
) -> Path:
    """Protobuf Foxglove image messages: ``channels`` topic → foxglove type name, ``messages``
    (topic, log time, bytes) in order."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from graspbag.schemas import protobuf_schema
    from mcap.writer import Writer

    types = {"foxglove.RawImage": RawImage, "foxglove.CompressedImage": CompressedImage}
    with path.open("wb") as f:
        w = Writer(f, chunk_size=chunk_size)
        w.start()
        schemas = {name: w.register_schema(name, "protobuf", protobuf_schema(t)) for name, t in types.items()}
        ids = {
            topic: w.register_channel(topic, "protobuf", schemas[kind]) for topic, kind in channels.items()
        }
        for topic, t, data in messages:
            w.add_message(ids[topic], t, data, t)
        w.finish()
    return path


def raw_frames_mcap(path: Path, n: int, topic: str = "/cam", chunk_size: int = 1 << 20) -> Path:
    return write_mcap(
        path,
        {topic: "foxglove.RawImage"},
        ((topic, T0 + i * PERIOD, raw_image(picture(i), T0 + i * PERIOD)) for i in range(n)),
        chunk_size,
    )


def chunk_offsets(path: Path) -> list[tuple[int, int]]:
    """(start, end) of every top-level Chunk record."""
    data = path.read_bytes()
    pos, out = 8, []
    while pos + 9 <= len(data):
        op = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        if op == 6:
            out.append((pos, pos + 9 + length))
        if op in (2, 15):
            break
        pos += 9 + length
    return out


def flip_byte(path: Path, out: Path, offset: int) -> Path:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x5A
    out.write_bytes(bytes(data))
    return out


def inflating_chunk_mcap(path: Path, inflated: int = 512 * 2**20) -> Path:
    """An unindexed MCAP whose one chunk is a tiny zstd frame that inflates to ``inflated`` bytes."""
    import zstandard
    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk, Footer, Header

    zeros = zstandard.ZstdCompressor(level=19).compress(b"\0" * min(inflated, 64 * 2**20))
    b = RecordBuilder()
    Header(profile="", library="hostile").write(b)
    Chunk(
        compression="zstd",
        data=zeros,
        message_start_time=T0,
        message_end_time=T0,
        uncompressed_crc=0,
        uncompressed_size=inflated,
    ).write(b)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(b)
    path.write_bytes(b"\x89MCAP0\r\n" + b.end() + b"\x89MCAP0\r\n")
    return path


def json_raw_image_mcap(path: Path, stamps_sec: list[int]) -> Path:
    """JSON foxglove.RawImage messages with the given header seconds (one may be absurd)."""
    import base64

    from mcap.writer import Writer

    schema = RAW_IMAGE_JSON_SCHEMA
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        ch = w.register_channel(
            "/cam", "json", w.register_schema("foxglove.RawImage", "jsonschema", json.dumps(schema).encode())
        )
        for i, sec in enumerate(stamps_sec):
            rgb = picture(i)
            msg = {
                "timestamp": {"sec": sec, "nsec": 0},
                "frame_id": "cam",
                "width": rgb.shape[1],
                "height": rgb.shape[0],
                "encoding": "rgb8",
                "step": rgb.shape[1] * 3,
                "data": base64.b64encode(rgb.tobytes()).decode(),
            }
            w.add_message(ch, T0 + i * PERIOD, json.dumps(msg).encode(), T0 + i * PERIOD)
        w.finish()
    return path


def png_declaring(width: int, height: int) -> bytes:
    """A small valid-looking PNG whose IHDR declares ``width`` x ``height`` (a decompression bomb)."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    idat = zlib.compress(b"\0" * 4096, 9)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def png_with_iend_holding_data(rgb: np.ndarray) -> bytes:
    """A real PNG whose IEND chunk holds four bytes, followed by a chunk that declares 3 GB: OpenCV
    reads past such an IEND and allocates what the next chunk declares (a fuzzer's find)."""
    body = png_bytes(rgb)[:-12]
    return body + struct.pack(">I", 4) + b"IEND" + b"data" + b"crc!" + struct.pack(">I", 3 << 30) + b"IEND"


def jpeg_declaring(width: int, height: int) -> bytes:
    """A real small JPEG whose frame header is rewritten to declare ``width`` x ``height``."""
    data = bytearray(jpeg_bytes(picture(0, 16, 16)))
    pos = 2
    while pos < len(data):
        marker = data[pos + 1]
        (length,) = struct.unpack_from(">H", data, pos + 2)
        if marker in (0xC0, 0xC2):
            struct.pack_into(">HH", data, pos + 5, height, width)
            break
        pos += 2 + length
    return bytes(data)


def ros_image(ts: object, i: int, t: int, **header: int) -> object:
    """A sensor_msgs/Image of picture ``i`` stamped ``t`` in a rosbags type store (ROS 1 headers take
    ``seq``)."""
    types = ts.types  # type: ignore[attr-defined]
    rgb = picture(i)
    sec, nsec = divmod(t, 10**9)
    stamp = types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
    return types["sensor_msgs/msg/Image"](
        header=types["std_msgs/msg/Header"](stamp=stamp, frame_id="cam", **header),
        height=rgb.shape[0],
        width=rgb.shape[1],
        encoding="rgb8",
        is_bigendian=0,
        step=rgb.shape[1] * 3,
        data=rgb.reshape(-1),
    )


def ros1_bag(path: Path, n: int, compression: str = "bz2", chunk_threshold: int = 20_000) -> Path:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    w = Writer(path)
    w.set_compression(Writer.CompressionFormat.BZ2 if compression == "bz2" else Writer.CompressionFormat.LZ4)
    w.chunk_threshold = chunk_threshold
    with w:
        conn = w.add_connection("/camera/image", "sensor_msgs/msg/Image", typestore=ts)
        for i in range(n):
            t = T0 + i * PERIOD
            msg = ros_image(ts, i, t, seq=i)
            w.write(conn, t, ts.serialize_ros1(msg, "sensor_msgs/msg/Image"))
    return path


def ros2_sqlite_bag(path: Path, n: int) -> Path:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    with Writer(path, version=8, storage_plugin=StoragePlugin.SQLITE3) as w:
        conn = w.add_connection("/camera/image", "sensor_msgs/msg/Image", typestore=ts)
        for i in range(n):
            t = T0 + i * PERIOD
            msg = ros_image(ts, i, t)
            w.write(conn, t, ts.serialize_cdr(msg, "sensor_msgs/msg/Image"))
    return path


def big_png_mcap(path: Path, n: int, side: int = 8000) -> Path:
    """``n`` legal ``side`` x ``side`` PNG frames (192 MB of pixels each at 8000 px, a few kB on disk)."""
    rgb = cv2.resize(picture(0), (side, side), interpolation=cv2.INTER_NEAREST)
    data = png_bytes(rgb)
    return write_mcap(
        path,
        {"/cam": "foxglove.CompressedImage"},
        (("/cam", T0 + i * PERIOD, compressed_image(data, T0 + i * PERIOD, "png")) for i in range(n)),
    )


def two_schemas_on_one_topic_mcap(path: Path, n: int, topic: str = "/cam") -> Path:
    """``topic`` carries ``sensor_msgs/msg/Image`` (CDR, ros2msg) and ``foxglove.RawImage`` (protobuf)
    on two channels, interleaved: what two drivers publishing one topic record."""
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from graspbag.schemas import protobuf_schema
    from mcap.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    text, _ = ts.generate_msgdef("sensor_msgs/msg/Image", ros_version=2)
    with path.open("wb") as f:
        w = Writer(f)
        w.start()
        ros = w.register_channel(
            topic, "cdr", w.register_schema("sensor_msgs/msg/Image", "ros2msg", text.encode())
        )
        fox = w.register_channel(
            topic, "protobuf", w.register_schema("foxglove.RawImage", "protobuf", protobuf_schema(RawImage))
        )
        for i in range(n):
            t = T0 + i * PERIOD
            w.add_message(ros, t, bytes(ts.serialize_cdr(ros_image(ts, i, t), "sensor_msgs/msg/Image")), t)
            w.add_message(fox, t + 1000, raw_image(picture(i + 100), t + 1000), t + 1000)
        w.finish()
    return path


def ros2_bag_without_definitions(path: Path, n: int) -> Path:
    """A ROS 2 sqlite3 bag as old rosbag2 recorders (Foxy, Galactic) wrote it: metadata version 5, no
    type hashes, no ``message_definitions`` table: readers must know the types themselves."""
    import sqlite3

    import yaml

    full = ros2_sqlite_bag(path.with_name(path.name + "-v8"), n)
    path.mkdir()
    db_name = f"{path.name}_0.db3"
    old = sqlite3.connect(next(full.glob("*.db3")))
    new = sqlite3.connect(path / db_name)
    new.execute(
        "CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL, "
        "serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL)"
    )
    new.execute(
        "CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, "
        "timestamp INTEGER NOT NULL, data BLOB NOT NULL)"
    )
    new.execute("CREATE INDEX timestamp_idx ON messages (timestamp ASC)")
    new.executemany(
        "INSERT INTO topics VALUES (?,?,?,?,?)",
        old.execute("SELECT id, name, type, serialization_format, offered_qos_profiles FROM topics"),
    )
    new.executemany(
        "INSERT INTO messages VALUES (?,?,?,?)",
        old.execute("SELECT id, topic_id, timestamp, data FROM messages"),
    )
    new.commit()
    new.close()
    old.close()
    meta = yaml.safe_load((full / "metadata.yaml").read_text())
    info = meta["rosbag2_bagfile_information"]
    info["version"] = 5
    for key in ("custom_data", "ros_distro"):
        info.pop(key, None)
    info["relative_file_paths"] = [db_name]
    info["files"][0]["path"] = db_name
    for t in info["topics_with_message_count"]:
        t["topic_metadata"].pop("type_description_hash", None)
    (path / "metadata.yaml").write_text(yaml.safe_dump(meta))
    return path


def _zstd_chunk(records: bytes, start_ns: int, end_ns: int) -> bytes:
    """A Chunk record holding ``records``, zstd-compressed."""
    import zstandard
    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk

    b = RecordBuilder()
    Chunk(
        compression="zstd",
        data=zstandard.ZstdCompressor(level=3).compress(records),
        message_start_time=start_ns,
        message_end_time=end_ns,
        uncompressed_crc=0,
        uncompressed_size=len(records),
    ).write(b)
    return bytes(b.end())


def frames_around_a_zero_chunk_mcap(path: Path, zeros: int, frames: int = 3) -> Path:
    """An MCAP without a summary section: a chunk of ``frames`` raw images, then a zstd chunk that
    inflates to ``zeros`` zero bytes (opcode 0, length 0, over and over), then ``frames`` more images;
    a few kB on disk. A reader that walks the zeros record by record takes minutes."""
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from graspbag.schemas import protobuf_schema
    from mcap.data_stream import RecordBuilder
    from mcap.records import Channel, DataEnd, Footer, Header, Message, Schema

    def images(first: int, with_channel: bool) -> bytes:
        b = RecordBuilder()
        if with_channel:
            Schema(id=1, name="foxglove.RawImage", encoding="protobuf", data=protobuf_schema(RawImage)).write(
                b
            )
            Channel(id=1, topic="/cam", message_encoding="protobuf", schema_id=1, metadata={}).write(b)
        for i in range(first, first + frames):
            t = T0 + i * PERIOD
            rgb = picture(i, 16, 12)
            Message(channel_id=1, sequence=i, log_time=t, publish_time=t, data=raw_image(rgb, t)).write(b)
        return bytes(b.end())

    b = RecordBuilder()
    Header(profile="", library="hostile").write(b)
    head = bytes(b.end())
    b = RecordBuilder()
    DataEnd(data_section_crc=0).write(b)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(b)
    tail = bytes(b.end())
    t_bomb = T0 + frames * PERIOD
    path.write_bytes(
        b"\x89MCAP0\r\n"
        + head
        + _zstd_chunk(images(0, True), T0, t_bomb - PERIOD)
        + _zstd_chunk(b"\0" * zeros, t_bomb, t_bomb)
        + _zstd_chunk(images(frames, False), t_bomb, t_bomb + frames * PERIOD)
        + tail
        + b"\x89MCAP0\r\n"
    )
    return path
