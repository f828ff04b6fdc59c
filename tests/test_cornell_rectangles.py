from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from graspbag.core.beliefmaps import BeliefMapConfig, encode
from graspbag.core.grasp import Grasp, angle_difference
from graspbag.core.metric import is_correct, polygon_iou
from graspbag.core.ranking import decode_map
from graspbag.datasets.cornell import largest_area_index, parse_rectangles, read_rectangles
from graspbag.errors import DatasetError

TEXT = (
    "253 319.7 \r\n309 324 \r\n307 350 \r\n251 345.7\r\n"
    "NaN NaN\r\n1 2\r\n3 4\r\n5 6\r\n"
    "10 10\n20 10\n20 15\n10 15\n"
)


def test_crlf_trailing_spaces_and_nan_groups() -> None:
    rf = parse_rectangles(TEXT)
    assert len(rf) == 2 and rf.skipped_nan == 1
    assert rf.corners[0].tolist() == [[253, 319.7], [309, 324], [307, 350], [251, 345.7]]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("1 2\n3 4\n5 6\n", r"3 vertices is not a whole number of rectangles"),
        ("1 2 3\n", r"<text>:1: expected a vertex 'x y'"),
        ("1 2\nabc 4\n", r"<text>:2: not a number"),
        ("1 2\n1 2\n1 2\ninf 2\n", r"infinite coordinate"),
    ],
)
def test_bad_rectangle_text_is_reported_with_its_line(text: str, message: str) -> None:
    with pytest.raises(DatasetError, match=message):
        parse_rectangles(text)


def test_missing_and_binary_files(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no such rectangle file"):
        read_rectangles(tmp_path / "pcd9999cpos.txt")
    binary = tmp_path / "pcd0000cpos.txt"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n")
    with pytest.raises(DatasetError, match="not a text file"):
        read_rectangles(binary)


def test_largest_area() -> None:
    rf = parse_rectangles(TEXT)
    assert largest_area_index(rf.corners) == 0


def test_real_sample_positives_survive_encode_decode(cornell_sample: Path) -> None:
    """The representation's oracle on real data: every positive comes back through the standard crop."""
    config = BeliefMapConfig()
    transform = config.centre_crop(640, 480)
    ious, angles, count, skipped = [], [], 0, 0
    for path in sorted((cornell_sample / "01").glob("pcd*cpos.txt")):
        rf = read_rectangles(path)
        skipped += rf.skipped_nan
        for corners in rf.corners:
            count += 1
            truth = Grasp.from_corners(corners)
            decoded = decode_map(encode(truth, transform, config), transform).grasp
            assert decoded is not None, f"{path.name}: {truth} decoded to no grasp"
            assert is_correct(decoded, [corners]), f"{path.name}: {truth} -> {decoded}"
            ious.append(polygon_iou(corners, decoded.corners()))
            angles.append(math.degrees(angle_difference(truth.theta_rad, decoded.theta_rad)))
    assert count > 200
    good = (np.array(ious) >= 0.8) & (np.array(angles) <= 5)
    assert good.mean() >= 0.99, f"median IoU {np.median(ious):.3f}, worst {min(ious):.3f}"
