"""Cornell (or a synthetic Cornell-format dataset) packaged as one MCAP file, and read back.

Per image, at one log time (the image's timestamp, 100 ms apart from a fixed epoch):

- ``/cornell/image``: ``foxglove.CompressedImage``, the original PNG bytes untouched;
- ``/cornell/annotations``: ``foxglove.ImageAnnotations``, positives green and negatives red as
  LINE_LOOPs plus the image name, with the image's timestamp so Foxglove overlays them;
- ``/cornell/depth``: ``foxglove.RawImage``, ``32FC1`` metres, when the directory has depth
  (``pcdNNNNd.tiff`` or the point clouds ``pcdNNNN.txt``; holes left as 0), for models that see depth
  (``graspbag run --depth-topic /cornell/depth``);
- ``/cornell/labels``: ``graspbag.CornellLabel`` JSON (``schemas/cornell_label.json``), naming the image
  topic and stamp it labels, so ``graspbag run`` over the file scores every frame (:mod:`graspbag.io.labels`).

Metadata ``graspbag.dataset`` holds the reader's report and ``graspbag.splits`` the fold of every image
for each split kind. Chunks are zstd-compressed; the same input gives the same bytes.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import DecodeError
from numpy.typing import NDArray

from graspbag import __version__
from graspbag.core.grasp import corners_from_records
from graspbag.datasets.cornell import CornellDataset, CornellReport, GraspSample, read_cornell
from graspbag.datasets.shapes import shape_order
from graspbag.datasets.splits import FOLDS, ImageKey, SplitKind, make_split
from graspbag.errors import DatasetError, GraspbagError, RecordingError
from graspbag.io.annotate import GREEN, RED, compressed_image, line_loop, text
from graspbag.io.mcapwriter import McapOutput
from graspbag.io.outputs import stamp_record
from graspbag.io.recordings import open_recording

IMAGE_TOPIC = "/cornell/image"
DEPTH_TOPIC = "/cornell/depth"
ANNOTATION_TOPIC = "/cornell/annotations"
LABEL_TOPIC = "/cornell/labels"
EPOCH_NS = 1_300_000_000 * 1_000_000_000  # 2011-03-13, around when Cornell was recorded
PERIOD_NS = 100_000_000
FRAME_ID = "cornell_camera"


def split_assignments(samples: tuple[GraspSample, ...], seed: int = 0) -> dict[str, dict[str, int]]:
    """For each split kind the data supports: image id → the fold that tests it (-1: train only)."""
    keys = [ImageKey(s.image_id, s.object_id, s.shape_class) for s in samples]
    out: dict[str, dict[str, int]] = {}
    for kind in SplitKind:
        try:
            folds = make_split(kind, keys, shape_order(), seed=seed)
        except DatasetError:
            continue  # e.g. no z.txt: only the image-wise split exists
        assignment = {str(k.image_id): -1 for k in keys}
        for fold in folds:
            for i in fold.test_ids:
                assignment[str(i)] = fold.index
        out[kind.value] = assignment
    return out


def depth_message(depth_m: NDArray[np.float32], stamp_ns: int, frame_id: str) -> RawImage:
    """A depth image in metres as ``foxglove.RawImage`` ``32FC1`` (little-endian rows, no padding)."""
    from graspbag.io.annotate import timestamp

    h, w = depth_m.shape
    data = np.ascontiguousarray(depth_m, dtype="<f4").tobytes()
    return RawImage(
        timestamp=timestamp(stamp_ns),
        frame_id=frame_id,
        width=w,
        height=h,
        encoding="32FC1",
        step=4 * w,
        data=data,
    )


def _jpeg(sample: GraspSample, quality: int) -> bytes:
    """A sample's image as JPEG of ``quality`` (4:2:0, libjpeg-turbo through simplejpeg)."""
    import simplejpeg

    return bytes(simplejpeg.encode_jpeg(sample.read_image(), quality, "RGB", "420"))


def write_cornell_mcap(
    dataset: CornellDataset,
    out: str | Path,
    force: bool = False,
    seed: int = 0,
    depth: bool = True,
    jpeg_quality: int | None = None,
) -> int:
    """Write ``dataset`` as MCAP (with each image's depth where the dataset has it and ``depth``; the
    images as JPEG of ``jpeg_quality``, else the dataset's PNG); returns the number of images written."""
    report = dataset.report
    with McapOutput(out, force=force) as mcap:
        image_ch = mcap.protobuf_channel(IMAGE_TOPIC, CompressedImage)
        depth_ch = (
            mcap.protobuf_channel(DEPTH_TOPIC, RawImage)
            if depth and any(s.has_depth for s in dataset.samples)
            else None
        )
        ann_ch = mcap.protobuf_channel(ANNOTATION_TOPIC, ImageAnnotations)
        label_ch = mcap.json_channel(LABEL_TOPIC, "cornell_label")
        for i, sample in enumerate(dataset.samples):
            t = EPOCH_NS + i * PERIOD_NS
            image = (
                (sample.read_png(), "png") if jpeg_quality is None else (_jpeg(sample, jpeg_quality), "jpeg")
            )
            mcap.write_proto(image_ch, t, compressed_image(*image, t, FRAME_ID))
            if depth_ch is not None and sample.has_depth:
                mcap.write_proto(depth_ch, t, depth_message(sample.read_depth(), t, FRAME_ID))
            ann = ImageAnnotations(
                points=[line_loop(c, GREEN, t) for c in sample.positives]
                + [line_loop(c, RED, t, thickness=1.0) for c in sample.negatives],
                texts=[text(8, 8, f"{sample.name} {sample.object_name or ''}".strip(), t)],
            )
            mcap.write_proto(ann_ch, t, ann)
            # The image topic and stamp it labels: graspbag run scores the frame (graspbag.io.labels).
            mcap.write_json(
                label_ch,
                t,
                {**sample.label(), "image_topic": IMAGE_TOPIC, "stamp_ns": t, "stamp": stamp_record(t)},
            )
        summary = report.as_dict()
        summary["root"] = Path(report.root).name  # not the absolute path: same input, same bytes
        mcap.metadata(
            "graspbag.dataset",
            {
                "format": "graspbag cornell-mcap 1",
                "graspbag_version": __version__,
                "report": summary,
                "topics": {
                    "image": IMAGE_TOPIC,
                    "annotations": ANNOTATION_TOPIC,
                    "labels": LABEL_TOPIC,
                    **({"depth": DEPTH_TOPIC} if depth_ch is not None else {}),
                },
            },
        )
        mcap.metadata("graspbag.overlays", {ANNOTATION_TOPIC: IMAGE_TOPIC})
        mcap.metadata(
            "graspbag.splits",
            {
                "seed": str(seed),
                "folds": {k.value: n for k, n in FOLDS.items()},
                **{kind: assignment for kind, assignment in split_assignments(dataset.samples, seed).items()},
            },
        )
    return len(dataset.samples)


def read_cornell_mcap(path: str | Path) -> CornellDataset:
    """Read a file written by :func:`write_cornell_mcap` back into the samples the directory gave."""
    p = Path(path)
    images: dict[int, bytes] = {}
    depths: dict[int, NDArray[np.float32]] = {}
    labels: dict[int, dict[str, Any]] = {}
    try:
        with open_recording(p) as rec:
            for message in rec.messages([IMAGE_TOPIC, LABEL_TOPIC, DEPTH_TOPIC]):
                if message.channel.topic == LABEL_TOPIC:
                    labels[message.log_time_ns] = json.loads(message.data)
                elif message.channel.topic == DEPTH_TOPIC:
                    depths[message.log_time_ns] = _depth(RawImage.FromString(message.data))
                else:
                    images[message.log_time_ns] = CompressedImage.FromString(message.data).data
            if rec.damaged:
                raise DatasetError(f"{p}: a damaged Cornell MCAP: {'; '.join(rec.damage_report()[:3])}")
            meta = rec.metadata()
    except (RecordingError, ValueError, DecodeError) as err:  # a damaged image or label message
        raise DatasetError(f"{p}: not a readable Cornell MCAP ({err})") from err
    if "graspbag.dataset" not in meta:
        raise DatasetError(
            f"{p}: no graspbag.dataset metadata; this MCAP was not written by graspbag convert"
        )
    missing = sorted(set(labels) ^ set(images))
    if missing:
        raise DatasetError(
            f"{p}: {len(missing)} log times have a label without an image or the reverse "
            f"(first at {missing[0]} ns)"
        )
    samples = []
    for t in sorted(labels):
        lab = labels[t]
        samples.append(
            GraspSample(
                image_id=int(lab["image_id"]),
                positives=_rectangles(lab["positives"]),
                negatives=_rectangles(lab["negatives"]),
                object_id=lab.get("object_id"),
                object_name=lab.get("object_name"),
                shape_class=lab.get("shape_class"),
                background=lab.get("background"),
                png_data=images[t],
                depth_m=depths.get(t),
            )
        )
    report_values = json.loads(meta["graspbag.dataset"]["report"])
    report = CornellReport(**{k: v for k, v in report_values.items() if k in CornellReport.__slots__})
    return CornellDataset(tuple(samples), report)


def _depth(m: RawImage) -> NDArray[np.float32]:
    if m.encoding != "32FC1" or m.step != 4 * m.width or len(m.data) != m.step * m.height:
        raise ValueError(f"a depth message is not {m.width}x{m.height} 32FC1 without padding")
    return np.frombuffer(m.data, dtype="<f4").reshape(m.height, m.width).astype(np.float32)


def _rectangles(records: list[dict[str, Any]]) -> NDArray[np.float64]:
    return np.array([corners_from_records(r["corners"]) for r in records], dtype=np.float64).reshape(-1, 4, 2)


def load_dataset(path: str | Path) -> CornellDataset:
    """A Cornell-format directory (real or synthetic) or a Cornell MCAP from ``graspbag convert``."""
    p = Path(path)
    if p.is_dir():
        return read_cornell(p)
    if not p.exists():
        raise DatasetError(f"{p}: no such dataset (a Cornell directory or a .mcap from graspbag convert)")
    with p.open("rb") as f:
        magic = f.read(8)
    if magic != b"\x89MCAP0\r\n":
        raise GraspbagError(f"{p}: neither a directory nor an MCAP file (starts with {magic!r})")
    return read_cornell_mcap(p)
