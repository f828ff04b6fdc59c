"""The Cornell grasp dataset: rectangle files, ``z.txt`` and the dataset directory.

Four lines per rectangle, one vertex ``x y`` per line (x = column, y = row, floats). Lines may end in
CRLF and carry trailing spaces, so lines are split on whitespace. A group with a ``NaN`` vertex (e.g.
``pcd0165cpos.txt``) is skipped and counted, never a crash.
"""

from __future__ import annotations

import contextlib
import math
import re
from collections import OrderedDict
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from graspbag.core.grasp import FloatArray, corner_records
from graspbag.errors import DatasetError
from graspbag.io.images import PNG_SIGNATURE, FrameError, png_size


@dataclass(frozen=True, slots=True)
class RectangleFile:
    """The rectangles of one file and what was skipped on the way."""

    corners: FloatArray  #: (N, 4, 2) vertices p0..p3 of each kept rectangle
    skipped_nan: int  #: 4-line groups dropped because a vertex was NaN

    def __len__(self) -> int:
        return int(self.corners.shape[0])


def parse_rectangles(text: str, source: str = "<text>") -> RectangleFile:
    """Parse the text of a Cornell rectangle file; ``source`` names it in error messages."""
    vertices: list[tuple[float, float]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != 2:
            raise DatasetError(
                f"{source}:{lineno}: expected a vertex 'x y' (2 numbers), got {line.strip()!r}"
            )
        try:
            vertices.append((float(fields[0]), float(fields[1])))
        except ValueError as err:
            raise DatasetError(f"{source}:{lineno}: not a number in {line.strip()!r}") from err
    if len(vertices) % 4:
        raise DatasetError(
            f"{source}: {len(vertices)} vertices is not a whole number of rectangles (4 lines each); "
            "the file is truncated or has a stray line"
        )
    groups = np.array(vertices, dtype=np.float64).reshape(-1, 4, 2)
    finite = np.isfinite(groups).all(axis=(1, 2))
    inf_groups = [i for i in np.flatnonzero(~finite) if not np.isnan(groups[i]).any()]
    if inf_groups:
        first = int(inf_groups[0])
        raise DatasetError(f"{source}:{4 * first + 1}: infinite coordinate in rectangle {first}")
    return RectangleFile(corners=groups[finite], skipped_nan=int((~finite).sum()))


def read_rectangles(path: str | Path) -> RectangleFile:
    """Read a Cornell rectangle file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="ascii", errors="strict")
    except FileNotFoundError as err:
        raise DatasetError(f"{p}: no such rectangle file") from err
    except UnicodeDecodeError as err:
        raise DatasetError(
            f"{p}: not a text file of 'x y' vertices ({err.reason} at byte {err.start})"
        ) from err
    return parse_rectangles(text, str(p))


def largest_area_index(corners: FloatArray) -> int:
    """Index of the largest-area rectangle (the single-grasp baseline's ground truth)."""
    if corners.shape[0] == 0:
        raise ValueError("no rectangles to choose from")
    areas = [math.dist(c[0], c[1]) * math.dist(c[1], c[2]) for c in corners]
    return int(np.argmax(areas))


# --- The dataset directory -------------------------------------------------------------------------

# Four digits in Cornell's own files; more in a synthetic set of over 9 900 images (pcd10000...).
_IMAGE = re.compile(r"^pcd(\d{4,})r\.png$")
_RECTS = re.compile(r"^pcd(\d{4,})c(pos|neg)\.txt$")
#: depth: the pcdNNNNd.tiff images many copies carry (metres, float32), else the point clouds pcdNNNN.txt
_DEPTH = re.compile(r"^pcd(\d{4,})d\.tiff?$")
_CLOUD = re.compile(r"^pcd(\d{4,})\.txt$")


def depth_from_cloud(text: str, shape: tuple[int, int], where: str) -> NDArray[np.float32]:
    """A Cornell point cloud (PCD ASCII, ``x y z rgb index`` per point, millimetres) as a depth image
    in metres, as GG-CNN's ``generate_cornell_depth`` makes one: each point's distance from the sensor at
    pixel ``(index // W, index % W)``; pixels without a point are 0 (holes, filled by the reader)."""
    depth = np.zeros(shape, np.float32)
    rows = []
    for line in text.splitlines():
        parts = line.split()
        if len(parts) == 5 and parts[0][:1] in "-.0123456789":
            rows.append(parts)
    if not rows:
        raise DatasetError(f"{where}: no points (expected PCD ASCII lines of x y z rgb index)")
    try:
        values = np.array(rows, dtype=np.float64)
    except ValueError as err:
        raise DatasetError(f"{where}: a point line is not five numbers ({err})") from err
    index = values[:, 4].astype(np.int64)
    ok = (index >= 0) & (index < shape[0] * shape[1]) & np.isfinite(values[:, :3]).all(axis=1)
    distance = np.sqrt((values[ok, :3] ** 2).sum(axis=1)) / 1000.0
    depth.reshape(-1)[index[ok]] = distance.astype(np.float32)
    return depth


@dataclass(frozen=True, slots=True, eq=False)
class GraspSample:
    """One annotated image: the unit of training and evaluation.

    The PNG bytes are read on demand from ``png_path`` (a directory) or held in ``png_data`` (an MCAP).
    """

    image_id: int
    positives: FloatArray  #: (N, 4, 2)
    negatives: FloatArray  #: (K, 4, 2)
    object_id: int | None = None
    object_name: str | None = None
    shape_class: str | None = None
    background: str | None = None
    png_path: Path | None = None
    png_data: bytes | None = None
    depth_path: Path | None = None  #: pcdNNNNd.tiff (metres) or the point cloud pcdNNNN.txt
    depth_m: NDArray[np.float32] | None = None  #: the depth image itself (from a Cornell MCAP)

    @property
    def name(self) -> str:
        return f"pcd{self.image_id:04d}"

    def read_png(self) -> bytes:
        if self.png_data is not None:
            return self.png_data
        if self.png_path is None:
            raise DatasetError(f"{self.name}: the sample has no image")
        try:
            return self.png_path.read_bytes()
        except OSError as err:
            raise DatasetError(f"{self.png_path}: cannot read the image ({err.strerror})") from err

    def read_image(self) -> NDArray[np.uint8]:
        """The image as RGB ``uint8`` ``(H, W, 3)``."""
        data = np.frombuffer(self.read_png(), dtype=np.uint8)
        bgr = cv2.imdecode(data, cv2.IMREAD_COLOR)
        if bgr is None:
            where = self.png_path or self.name
            raise DatasetError(f"{where}: not a decodable PNG/JPEG image ({len(data)} bytes)")
        return np.ascontiguousarray(bgr[:, :, ::-1])

    @property
    def has_depth(self) -> bool:
        return self.depth_m is not None or self.depth_path is not None

    def read_depth(self) -> NDArray[np.float32]:
        """The depth image ``(H, W)`` in metres, 0 where there is none (the image's size)."""
        if self.depth_m is not None:
            return self.depth_m
        p = self.depth_path
        if p is None:
            raise DatasetError(
                f"{self.name}: no depth image (a depth model needs pcdNNNNd.tiff or the point cloud pcdNNNN.txt "
                "beside the image, or a Cornell MCAP converted from such a directory)"
            )
        if p.suffix == ".txt":
            h, w = self.read_image().shape[:2]
            try:
                return depth_from_cloud(p.read_text("ascii", errors="replace"), (h, w), str(p))
            except OSError as err:
                raise DatasetError(f"{p}: cannot read the point cloud ({err.strerror})") from err
        depth = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if depth is None or depth.ndim != 2:
            raise DatasetError(f"{p}: not a one-channel depth TIFF")
        out = np.nan_to_num(depth.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
        out[out < 0] = 0.0
        return out

    def label(self) -> dict[str, object]:
        """Everything but the pixels, as plain JSON values (the Cornell-MCAP label message); what
        z.txt does not give is left out, never null."""
        optional = {
            "object_id": self.object_id,
            "object_name": self.object_name,
            "shape_class": self.shape_class,
            "background": self.background,
        }
        return {
            "image_id": self.image_id,
            "name": self.name,
            **{k: v for k, v in optional.items() if v is not None},
            "positives": [{"corners": corner_records(r, decimals=None)} for r in self.positives],
            "negatives": [{"corners": corner_records(r, decimals=None)} for r in self.negatives],
        }


class ImageStore(Mapping[int, NDArray[np.uint8]]):
    """Decoded images by id, read when first used and kept while they fit ``budget_bytes``: every
    image of a real sample stays decoded; of a synthetic set of tens of thousands (0.9 MB each
    decoded, 18 GB for 20 000), the most recently used, the rest read again when next needed."""

    def __init__(self, samples: Iterable[GraspSample], budget_bytes: int = 1 << 30) -> None:
        self._samples = {s.image_id: s for s in samples}
        self._budget = budget_bytes
        self._cache: OrderedDict[int, NDArray[np.uint8]] = OrderedDict()
        self._bytes = 0

    def __getitem__(self, image_id: int) -> NDArray[np.uint8]:
        hit = self._cache.get(image_id)
        if hit is not None:
            self._cache.move_to_end(image_id)
            return hit
        image = self._samples[image_id].read_image()
        self._cache[image_id] = image
        self._bytes += image.nbytes
        while self._bytes > self._budget and len(self._cache) > 1:
            _, old = self._cache.popitem(last=False)
            self._bytes -= old.nbytes
        return image

    def __iter__(self) -> Iterator[int]:
        return iter(self._samples)

    def __len__(self) -> int:
        return len(self._samples)

    @property
    def decoded(self) -> int:
        """How many images are held decoded now."""
        return len(self._cache)

    def size(self, image_id: int) -> tuple[int, int]:
        """(width, height), from a PNG's header where it is not decoded yet."""
        hit = self._cache.get(image_id)
        if hit is None:
            data = self._samples[image_id].read_png()
            if data.startswith(PNG_SIGNATURE):
                with contextlib.suppress(FrameError):
                    return png_size(data)
            hit = self[image_id]  # a JPEG, or a PNG that does not hold up: decoding says what is wrong
        return hit.shape[1], hit.shape[0]


@dataclass(slots=True)
class CornellReport:
    """What the reader found and every quirk it handled."""

    root: str
    layout: str = "flat"
    images: int = 0
    positives: int = 0
    negatives: int = 0
    nan_groups_skipped: int = 0
    files_with_nan: list[str] = field(default_factory=list)
    images_without_positives: list[int] = field(default_factory=list)
    images_missing_from_z: list[int] = field(default_factory=list)
    images_without_rectangle_files: list[int] = field(default_factory=list)
    rectangle_files_without_image: list[int] = field(default_factory=list)
    z_conflicts: list[int] = field(default_factory=list)
    has_z: bool = False
    has_background_mapping: bool = False
    objects: int = 0
    object_names: int = 0
    other_files: dict[str, int] = field(default_factory=dict)
    depth_images: int = 0  #: images with a depth image (pcdNNNNd.tiff) or a point cloud (pcdNNNN.txt)

    def lines(self) -> list[str]:
        """A human-readable account, one fact a line."""

        def ids(values: list[int]) -> str:
            shown = ", ".join(f"pcd{v:04d}" for v in values[:8])
            return shown + (f" and {len(values) - 8} more" if len(values) > 8 else "")

        out = [
            f"{self.root}: {self.images} images ({self.layout} layout), {self.positives} positive and "
            f"{self.negatives} negative rectangles",
            f"objects: {self.objects} ids, {self.object_names} names"
            + ("" if self.has_z else " (no z.txt: object- and shape-wise splits unavailable)"),
        ]
        if self.depth_images:
            out.append(f"depth: {self.depth_images} of {self.images} images (pcdNNNNd.tiff or pcdNNNN.txt)")
        if self.nan_groups_skipped:
            out.append(
                f"skipped {self.nan_groups_skipped} rectangles with NaN vertices in "
                f"{', '.join(self.files_with_nan[:8])}"
            )
        for label, values in (
            ("images without positive rectangles (left out)", self.images_without_positives),
            ("images missing from z.txt (no object id)", self.images_missing_from_z),
            ("images without rectangle files (left out)", self.images_without_rectangle_files),
            ("rectangle files without an image (ignored)", self.rectangle_files_without_image),
            ("images with conflicting z.txt lines (first kept)", self.z_conflicts),
        ):
            if values:
                out.append(f"{label}: {len(values)}: {ids(values)}")
        if self.other_files:
            other = ", ".join(f"{n} {ext or '(no suffix)'}" for ext, n in sorted(self.other_files.items()))
            out.append(f"other files tolerated: {other}")
        return out

    def as_dict(self) -> dict[str, object]:
        return {k: getattr(self, k) for k in self.__slots__}


@dataclass(frozen=True, slots=True)
class ObjectInfo:
    object_id: int
    object_name: str
    background: str | None


def parse_z(text: str, source: str = "z.txt") -> tuple[dict[int, ObjectInfo], list[int]]:
    """``z.txt`` as an image → object table (one line per rectangle: deduplicated by image id).

    Returns the table and the image ids whose lines disagree (the first line is kept).
    """
    table: dict[int, ObjectInfo] = {}
    conflicts: list[int] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) < 3:
            raise DatasetError(f"{source}:{lineno}: expected 'image_id object_id object_name [background]'")
        try:
            image_id, object_id = int(fields[0]), int(fields[1])
        except ValueError as err:
            raise DatasetError(f"{source}:{lineno}: image and object ids must be integers: {line!r}") from err
        info = ObjectInfo(object_id, fields[2], fields[3] if len(fields) > 3 else None)
        known = table.setdefault(image_id, info)
        if known != info and image_id not in conflicts:
            conflicts.append(image_id)
    return table, conflicts


def parse_background_mapping(text: str) -> dict[int, str]:
    """``backgroundMapping.txt``: ``pcdNNNNr.png pcdb_MMMMr.png`` per line → image id → background."""
    out: dict[int, str] = {}
    for line in text.splitlines():
        fields = line.split()
        if len(fields) >= 2 and (m := _IMAGE.match(fields[0])):
            out[int(m.group(1))] = fields[1].removesuffix(".png").removesuffix("r")
    return out


@dataclass(frozen=True, slots=True)
class CornellDataset:
    samples: tuple[GraspSample, ...]
    report: CornellReport


def read_cornell(root: str | Path) -> CornellDataset:
    """Read a Cornell grasp directory (folders ``01``…``10`` or flat) with ``z.txt`` when present."""
    from graspbag.datasets.shapes import shape_class

    base = Path(root)
    if not base.is_dir():
        raise DatasetError(f"{base}: not a directory (expected a Cornell dataset folder)")
    report = CornellReport(root=str(base))
    images: dict[int, Path] = {}
    rects: dict[tuple[int, str], Path] = {}
    depths: dict[int, Path] = {}
    clouds: dict[int, Path] = {}
    folders = sorted(p for p in base.iterdir() if p.is_dir() and p.name.isdigit())
    report.layout = "folders" if folders else "flat"
    for folder in [base, *folders]:
        for p in sorted(folder.iterdir()):
            if p.is_dir():
                continue
            if m := _IMAGE.match(p.name):
                images[int(m.group(1))] = p
            elif m := _RECTS.match(p.name):
                rects[(int(m.group(1)), m.group(2))] = p
            elif m := _DEPTH.match(p.name):
                depths[int(m.group(1))] = p
            elif m := _CLOUD.match(p.name):
                clouds[int(m.group(1))] = p
            elif folder is not base or p.name not in ("z.txt", "backgroundMapping.txt"):
                report.other_files[p.suffix] = report.other_files.get(p.suffix, 0) + 1

    z_path = base / "z.txt"
    z_table: dict[int, ObjectInfo] = {}
    if z_path.is_file():
        report.has_z = True
        z_table, report.z_conflicts = parse_z(z_path.read_text("ascii", errors="replace"), str(z_path))
    bg_path = base / "backgroundMapping.txt"
    backgrounds: dict[int, str] = {}
    if bg_path.is_file():
        report.has_background_mapping = True
        backgrounds = parse_background_mapping(bg_path.read_text("ascii", errors="replace"))

    report.rectangle_files_without_image = sorted({i for i, _ in rects} - set(images))
    samples = []
    for image_id, png in sorted(images.items()):
        pos_path, neg_path = rects.get((image_id, "pos")), rects.get((image_id, "neg"))
        if pos_path is None:
            report.images_without_rectangle_files.append(image_id)
            continue
        pos = read_rectangles(pos_path)
        neg = read_rectangles(neg_path) if neg_path else RectangleFile(np.zeros((0, 4, 2)), 0)
        for path, rf in ((pos_path, pos), (neg_path, neg)):
            if rf.skipped_nan and path is not None:
                report.nan_groups_skipped += rf.skipped_nan
                report.files_with_nan.append(path.name)
        if len(pos) == 0:
            report.images_without_positives.append(image_id)
            continue
        info = z_table.get(image_id)
        if info is None and report.has_z:
            report.images_missing_from_z.append(image_id)
        samples.append(
            GraspSample(
                image_id=image_id,
                positives=pos.corners,
                negatives=neg.corners,
                object_id=info.object_id if info else None,
                object_name=info.object_name if info else None,
                shape_class=shape_class(info.object_name) if info else None,
                background=(info.background if info and info.background else backgrounds.get(image_id)),
                png_path=png,
                depth_path=depths.get(image_id) or clouds.get(image_id),
            )
        )
    report.images = len(samples)
    report.positives = sum(len(s.positives) for s in samples)
    report.negatives = sum(len(s.negatives) for s in samples)
    report.depth_images = sum(s.has_depth for s in samples)
    report.objects = len({s.object_id for s in samples if s.object_id is not None})
    report.object_names = len({s.object_name for s in samples if s.object_name is not None})
    if not samples:
        raise DatasetError(
            f"{base}: no usable images (expected pcdNNNNr.png with pcdNNNNcpos.txt, flat or in folders 01…10)"
        )
    return CornellDataset(tuple(samples), report)
