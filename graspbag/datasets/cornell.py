"""Cornell grasp rectangle files (``pcdNNNNcpos.txt`` / ``pcdNNNNcneg.txt``).

Four lines per rectangle, one vertex ``x y`` per line (x = column, y = row, floats). Lines may end in
CRLF and carry trailing spaces, so lines are split on whitespace. A group with a ``NaN`` vertex (e.g.
``pcd0165cpos.txt``) is skipped and counted, never a crash.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from graspbag.errors import DatasetError
from graspbag.grasp import FloatArray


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
