"""One target per parser of untrusted bytes, each feeding the bytes through graspbag's own entry point.

The invariant of every target: the input ends as a result or as one of graspbag's own errors
(:class:`~graspbag.errors.GraspbagError`), never another exception; the runner adds a time limit per
input and an address-space limit. The targets need no fuzzer (``replay`` runs one on an input): the
suite replays every regression input under ``tests/data/fuzz/<target>/``.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import shutil
import struct
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from graspbag.errors import GraspbagError

ROOT = Path(__file__).resolve().parents[1]
_SCRATCH = Path(tempfile.mkdtemp(prefix="graspbag-fuzz-"))  #: one per process, removed at its exit
atexit.register(shutil.rmtree, _SCRATCH, ignore_errors=True)


class Reader:
    """Structured values from the front of an input, so that one byte string drives several fields
    (a stand-in for libFuzzer's data provider that needs no fuzzer, for replay)."""

    def __init__(self, data: bytes) -> None:
        self.data, self.at = data, 0

    def take(self, n: int) -> bytes:
        out = self.data[self.at : self.at + n]
        self.at += len(out)
        return out

    def int(self, n: int) -> int:
        return int.from_bytes(self.take(n).ljust(n, b"\0"), "little")

    def rest(self) -> bytes:
        return self.take(len(self.data))


def _file(name: str, data: bytes) -> Path:
    path = _SCRATCH / name
    path.write_bytes(data)
    return path


def _read_recording(path: Path) -> None:
    """Everything ``graspbag info`` and ``run`` read of a recording: its topics, every message and its
    decoding, the damage found."""
    from graspbag.io.recordings import open_recording

    with open_recording(path) as rec:
        topics = [s.channel.topic for s in rec.topics()]
        for m in rec.messages(topics):
            with contextlib.suppress(GraspbagError):  # an undecodable message: the reading goes on
                rec.deserialise(m)
        rec.losses  # noqa: B018 - the damage report is read too


def mcap(data: bytes) -> None:
    """An MCAP file (indexed or not, damaged or not) through ``open_recording`` and the scanner."""
    _read_recording(
        _file("input.mcap", b"\x89MCAP0\r\n" + data if not data.startswith(b"\x89MCAP") else data)
    )


def ros1(data: bytes) -> None:
    """A ROS 1 bag (records, bz2/lz4 chunks, the index) through graspbag's reader."""
    header = b"#ROSBAG V2.0\n"
    _read_recording(_file("input.bag", data if data.startswith(b"#ROSBAG") else header + data))


def ros2(data: bytes) -> None:
    """A ROS 2 bag directory: ``metadata.yaml`` (the first field) and an sqlite3 database (the rest)."""
    r = Reader(data)
    yaml = r.take(r.int(2))
    directory = _SCRATCH / "bag"
    directory.mkdir(exist_ok=True)
    for old in directory.iterdir():
        old.unlink()
    (directory / "metadata.yaml").write_bytes(yaml)
    (directory / "ros2_sqlite3.db3").write_bytes(r.rest())  # the name the seed's metadata lists
    _read_recording(directory)


_ENCODINGS = (
    "rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16", "8UC1", "8UC3", "16UC1", "bayer_rggb8",
    "bayer_bggr8", "bayer_gbrg8", "bayer_grbg8", "yuv422", "uyvy", "yuyv", "jpeg", "png", "RGB8", "",
)  # fmt: skip


def images(data: bytes) -> None:
    """An image message's fields as every supported message type carries them: raw pixels with width,
    height, step, encoding and endianness, or compressed bytes with a format (JPEG and PNG declared
    sizes, decoding), or a JSON ``foxglove.*`` image."""
    from graspbag.io.images import ImageFields, decode_compressed_checked, decode_pixels

    r = Reader(data)
    kind = r.int(1) % 3
    if kind == 2:  # a JSON foxglove image, as the MCAP reader decodes it
        from graspbag.io.images import to_frame
        from graspbag.io.recordings import Channel, RawMessage

        try:
            decoded = json.loads(r.rest().decode("utf-8", "replace"))
        except ValueError:
            return
        msgtype = ("foxglove.RawImage", "foxglove.CompressedImage")[data[0] >> 7 if data else 0]
        channel = Channel(topic="/cam", msgtype=msgtype, encoding="json", schema_encoding="jsonschema")
        to_frame(RawMessage(channel, 0, b""), decoded)
        return
    width, height, step = r.int(2), r.int(2), r.int(4)
    name = r.int(1)
    encoding = _ENCODINGS[name % len(_ENCODINGS)] if name < 200 else r.take(name - 200).decode("latin-1")
    fields = ImageFields(
        stamp_ns=0, frame_id="cam", compressed=kind == 1, data=r.rest(), width=width, height=height,
        encoding=encoding, step=step, big_endian=bool(name & 1),
    )  # fmt: skip
    if kind == 1:
        decode_compressed_checked(fields)
    else:
        decode_pixels(fields)


def cornell(data: bytes) -> None:
    """Cornell's rectangle files (``cpos``/``cneg``) and ``z.txt``, and the background mapping."""
    from graspbag.datasets.cornell import parse_background_mapping, parse_rectangles, parse_z

    text = data.decode("latin-1")
    parse_rectangles(text, "pcd0100cpos.txt")
    parse_z(text)
    parse_background_mapping(text)


def entry(data: bytes) -> None:
    """``graspbag run``'s whole entry on MCAP or ROS 1 bag bytes (the first byte picks): the recording
    opened, every pre-pass (image topics and graspbag's own heatmaps, metadata, the frame count, the ROI
    check, the labels) and the first frames deserialised, decoded, cropped and labelled as the reader
    stage does them. The network is left out: bytes reach it only as pixels."""
    from graspbag.datasets.preprocess import PreprocessConfig
    from graspbag.io.labels import inside
    from graspbag.io.recordings import open_recording
    from graspbag.run.config import RunConfig, RunSummary
    from graspbag.run.pipeline import pre_passes
    from graspbag.run.reader import decode_frame, deserialise_frame
    from graspbag.run.sinks import FrameResult

    r = Reader(data)
    kind = r.int(1)
    body = r.rest()
    if kind & 1:
        path = _file("entry.bag", body if body.startswith(b"#ROSBAG") else b"#ROSBAG V2.0\n" + body)
    else:
        path = _file("entry.mcap", body if body.startswith(b"\x89MCAP") else b"\x89MCAP0\r\n" + body)
    roi = (kind >> 1 & 7, kind >> 4 & 3, 2 + (kind >> 6)) if kind & 2 else None
    config = RunConfig(path, _SCRATCH / "entry-out.mcap", roi=roi)
    with open_recording(path) as rec:
        plan = pre_passes(rec, config, RunSummary())
        for i, message in enumerate(rec.messages(plan.topics)):
            if i == 4:
                break
            frame = FrameResult(plan.sources.route(message))
            decode_frame(deserialise_frame(rec, frame), frame, PreprocessConfig(), roi, 1 + (kind >> 7))
            f = frame.frame
            labels = plan.labels.take(f.topic, f.stamp_ns) if f is not None else None
            if labels is not None and f is not None:
                inside(labels, f.width_px, f.height_px, plan.labels.problems)


def checkpoint(data: bytes) -> None:
    """A checkpoint (``load_checkpoint`` and building its network, float and int8), and the files people
    pass around besides: a baseline and a compare input read back, a layout's output."""
    r = Reader(data)
    which = r.int(1) % 3
    body = r.rest()
    if which == 0:
        from graspbag.model.checkpoint import load_checkpoint

        ckpt = load_checkpoint(_file("model.pt", body))
        if sum(v.numel() for v in ckpt.state_dict.values() if hasattr(v, "numel")) < 50_000_000:
            ckpt.build_for("int8" if ckpt.int8_openvino is not None else "fp32")
    elif which == 1:
        from graspbag.review.compare import load_sides

        load_sides(_file("baseline.json", body))
    else:
        from graspbag.review.layout import layout_of_output

        layout_of_output(_file("output.mcap", body))


@dataclass(frozen=True)
class Target:
    name: str
    run: Callable[[bytes], None]
    modules: tuple[str, ...]  #: the modules it exercises (what its coverage is of)


TARGETS = {
    t.name: t
    for t in (
        Target(
            "mcap",
            mcap,
            (
                "graspbag.io.mcapscan",
                "graspbag.io.mcapsummary",
                "graspbag.io.mcapreader",
                "graspbag.io.recordings",
            ),
        ),
        Target("ros1", ros1, ("graspbag.io.ros1walk", "graspbag.io.bagreader", "graspbag.io.recordings")),
        Target("ros2", ros2, ("graspbag.io.bagreader", "graspbag.io.mcapreader", "graspbag.io.recordings")),
        Target("images", images, ("graspbag.io.images",)),
        Target("cornell", cornell, ("graspbag.datasets.cornell",)),
        Target("entry", entry, ("graspbag.run.pipeline", "graspbag.run.inputs", "graspbag.io.labels")),
        Target("checkpoint", checkpoint, ("graspbag.model.checkpoint", "graspbag.review.compare.sides")),
    )
}


def replay(target: str, data: bytes) -> None:
    """One input through one target: graspbag's own errors are results; anything else propagates."""
    with contextlib.suppress(GraspbagError):
        TARGETS[target].run(data)


def _tiny_mcap(chunk_size: int, indexed: bool, labels: bool = False) -> bytes:
    """Two 4x3 RGB frames (foxglove.RawImage, protobuf) and a JSON one, chunked or not, with or without
    the summary (and a label of the second frame): small inputs run thousands of times a second."""
    import io

    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from graspbag.schemas import protobuf_schema
    from mcap.writer import IndexType, Writer

    out = io.BytesIO()
    w = Writer(out, chunk_size=chunk_size, index_types=IndexType.ALL if indexed else IndexType.NONE,
               use_summary_offsets=indexed, use_statistics=indexed, use_chunking=chunk_size > 0)  # fmt: skip
    w.start()
    proto = w.register_schema("foxglove.RawImage", "protobuf", protobuf_schema(RawImage))
    js = w.register_schema("foxglove.RawImage", "jsonschema", b'{"type": "object"}')
    cam = w.register_channel("/cam", "protobuf", proto)
    cam_json = w.register_channel("/cam_json", "json", js)
    for i in range(2):
        m = RawImage(width=4, height=3, encoding="rgb8", step=12, data=bytes(range(i, i + 36)), frame_id="c")
        w.add_message(cam, i, m.SerializeToString(), i)
    doc = {"timestamp": {"sec": 0, "nsec": 1}, "frame_id": "c", "width": 1, "height": 1, "encoding": "mono8",
           "step": 1, "data": "AA=="}  # fmt: skip
    w.add_message(cam_json, 2, json.dumps(doc).encode(), 2)
    if labels:
        from graspbag.schemas import json_schema_bytes

        from graspbag.io.labels import label_record

        schema = w.register_schema("graspbag.GraspLabels", "jsonschema", json_schema_bytes("grasp_labels"))
        label = label_record("/cam", 1, [[(0, 0), (3, 0), (3, 2), (0, 2)]])
        w.add_message(w.register_channel("/labels", "json", schema), 3, json.dumps(label).encode(), 3)
    w.finish()  # type: ignore[no-untyped-call]
    return out.getvalue()


def _tiny_bag(compression: str) -> bytes:
    """A ROS 1 bag of two 4x3 sensor_msgs/Image frames (rosbags' writer), bz2, lz4 or uncompressed."""
    import numpy as np
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    path = _SCRATCH / f"seed-{compression}.bag"
    path.unlink(missing_ok=True)
    w = Writer(path)
    if compression != "none":
        w.set_compression(getattr(Writer.CompressionFormat, compression.upper()))
    t = ts.types
    with w:
        conn = w.add_connection("/cam", "sensor_msgs/msg/Image", typestore=ts)
        for i in range(2):
            header = t["std_msgs/msg/Header"](
                seq=i, stamp=t["builtin_interfaces/msg/Time"](sec=1, nanosec=i), frame_id="c"
            )
            msg = t["sensor_msgs/msg/Image"](header=header, height=3, width=4, encoding="rgb8", is_bigendian=0,
                                             step=12, data=np.arange(36, dtype=np.uint8))  # fmt: skip
            w.write(conn, 1_000_000_000 + i, ts.serialize_ros1(msg, "sensor_msgs/msg/Image"))
    return path.read_bytes()


def seeds(target: str) -> list[bytes]:
    """Starting inputs: small generated cases (and the small fixtures), per target."""
    fixtures = ROOT / "fixtures"
    if target == "mcap":
        return [_tiny_mcap(0, False), _tiny_mcap(200, True), _tiny_mcap(1 << 20, True)]
    if target == "ros1":
        return [_tiny_bag(c) for c in ("none", "bz2", "lz4")]
    if target == "ros2":
        yaml = (fixtures / "ros2_sqlite3" / "metadata.yaml").read_bytes()
        db = next((fixtures / "ros2_sqlite3").glob("*.db3")).read_bytes()
        return [struct.pack("<H", len(yaml)) + yaml + db]
    if target == "images":
        import cv2
        import numpy as np

        rgb = (np.arange(8 * 6 * 3) % 251).astype(np.uint8).reshape(6, 8, 3)
        raw = [bytes([0]) + struct.pack("<HHI", 8, 6, 24) + bytes([i]) + rgb.tobytes() for i in range(16)]
        jpeg = (
            bytes([1]) + struct.pack("<HHI", 0, 0, 0) + bytes([16]) + cv2.imencode(".jpg", rgb)[1].tobytes()
        )
        png = bytes([1]) + struct.pack("<HHI", 0, 0, 0) + bytes([17]) + cv2.imencode(".png", rgb)[1].tobytes()
        js = (
            bytes([2])
            + json.dumps(
                {"width": 2, "height": 1, "encoding": "rgb8", "step": 6, "data": "AAECAwQF", "frame_id": "c"}
            ).encode()
        )
        return [*raw, jpeg, png, js]
    if target == "cornell":
        return [b"253.0 319.7\n309.0 324.0\n307.0 350.0\n251.0 345.0\n", b"1 0 1 bowl\n2 0 1 mug\n"]
    if target == "entry":
        return [b"\0" + _tiny_mcap(200, True, labels=True), b"\2" + _tiny_mcap(0, False, labels=True),
                b"\x83" + _tiny_mcap(1 << 20, True), b"\1" + _tiny_bag("bz2")]  # fmt: skip
    if target == "checkpoint":
        from graspbag.model.shipped import demo_checkpoint

        baseline = (fixtures / "baselines" / "foxglove_protobuf.json").read_bytes()
        return [b"\0" + demo_checkpoint().read_bytes()[:400_000], b"\1" + baseline,
                b"\2" + (fixtures / "foxglove_json.mcap").read_bytes()]  # fmt: skip
    raise KeyError(target)
