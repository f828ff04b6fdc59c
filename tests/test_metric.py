from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from graspbag.core.grasp import Grasp
from graspbag.core.metric import MetricConfig, is_correct, match_grasp, polygon_area, polygon_iou

grasps = st.builds(
    Grasp,
    x_px=st.floats(0, 60),
    y_px=st.floats(0, 60),
    theta_rad=st.floats(-math.pi, math.pi),
    h_px=st.floats(2, 40),
    w_px=st.floats(2, 60),
)


def _chords(poly: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact [left, right] extent of a convex polygon on each horizontal line y."""
    lo = np.full(ys.shape, np.inf)
    hi = np.full(ys.shape, -np.inf)
    for (x0, y0), (x1, y1) in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        if y0 == y1:
            continue
        t = (ys - y0) / (y1 - y0)
        inside = (t >= 0) & (t <= 1)
        xs = x0 + t * (x1 - x0)
        lo = np.where(inside, np.minimum(lo, xs), lo)
        hi = np.where(inside, np.maximum(hi, xs), hi)
    return lo, hi


def reference_iou(a: np.ndarray, b: np.ndarray, lines: int = 20000) -> float:
    """Brute force: integrate exact chord lengths over many horizontal lines (midpoint rule)."""
    y0 = min(a[:, 1].min(), b[:, 1].min())
    y1 = max(a[:, 1].max(), b[:, 1].max())
    dy = (y1 - y0) / lines
    ys = y0 + (np.arange(lines) + 0.5) * dy
    la, ha = _chords(a, ys)
    lb, hb = _chords(b, ys)
    len_a = np.clip(ha - la, 0, None)
    len_b = np.clip(hb - lb, 0, None)
    inter = np.clip(np.minimum(ha, hb) - np.maximum(la, lb), 0, None)
    inter = np.where(np.isfinite(inter), inter, 0)
    i = inter.sum() * dy
    u = (np.nan_to_num(len_a).sum() + np.nan_to_num(len_b).sum()) * dy - i
    return float(i / u) if u > 0 else 0.0


@settings(max_examples=60, deadline=None)
@given(grasps, grasps)
def test_iou_is_symmetric_bounded_and_exact(a: Grasp, b: Grasp) -> None:
    pa, pb = a.corners(), b.corners()
    iou = polygon_iou(pa, pb)
    assert 0.0 <= iou <= 1.0
    assert iou == pytest.approx(polygon_iou(pb, pa), abs=1e-9)
    assert iou == pytest.approx(reference_iou(pa, pb), abs=1e-3)


@given(grasps)
def test_iou_with_itself_is_one_whatever_the_winding(a: Grasp) -> None:
    p = a.corners()
    assert polygon_iou(p, p) == pytest.approx(1.0, abs=1e-5)
    assert polygon_iou(p, p[::-1]) == pytest.approx(1.0, abs=1e-5)
    # A self-intersecting vertex order still means the same quadrilateral.
    assert polygon_iou(p, p[[0, 2, 1, 3]]) == pytest.approx(1.0, abs=1e-5)


def test_iou_known_values() -> None:
    sq = np.array([(0, 0), (10, 0), (10, 10), (0, 10)], float)
    assert polygon_iou(sq, sq + (5, 0)) == pytest.approx(50 / 150)
    assert polygon_iou(sq, sq + (10, 0)) == 0.0
    assert polygon_iou(sq, sq + (100, 100)) == 0.0
    assert polygon_area(sq) == 100
    # Far from the origin the float32 clipping must keep its precision.
    assert polygon_iou(sq + 1e4, sq + (1e4 + 5, 1e4)) == pytest.approx(50 / 150, abs=1e-6)


def test_metric_thresholds() -> None:
    truth = Grasp(100, 100, 0.0, 20, 40)
    gts = [truth.corners()]
    assert is_correct(truth, gts)
    # 30° is inside the limit, 31° outside; IoU stays high.
    assert is_correct(Grasp(100, 100, math.radians(30), 20, 40), gts)
    assert not is_correct(Grasp(100, 100, math.radians(31), 20, 40), gts)
    # Shifted until IoU drops under 0.25: (40-d)/(40+d) <= 0.25 for d >= 24.
    assert is_correct(Grasp(123, 100, 0.0, 20, 40), gts)
    assert not is_correct(Grasp(125, 100, 0.0, 20, 40), gts)
    assert not is_correct(None, gts)
    assert not is_correct(truth, [])


def test_any_ground_truth_counts() -> None:
    gts = [Grasp(0, 0, 0, 10, 10).corners(), Grasp(100, 100, 1.0, 20, 40).corners()]
    m = match_grasp(Grasp(100, 100, 1.0, 20, 40), gts)
    assert m.correct and m.truth_index == 1 and m.best_iou == pytest.approx(1.0, abs=1e-5)
    miss = match_grasp(Grasp(300, 300, 0, 10, 10), gts)
    assert not miss.correct and miss.best_iou == 0.0


def test_metric_config_is_validated() -> None:
    with pytest.raises(ValueError, match="iou_threshold"):
        MetricConfig(iou_threshold=1.5)
    with pytest.raises(ValueError, match="angle_threshold_deg"):
        MetricConfig(angle_threshold_deg=0)


def test_nested_rectangles_with_nearly_collinear_edges() -> None:
    # OpenCV 5.1's intersectConvexConvex returns 0 here; the metric must not.
    a = Grasp(40.000003814697266, 40.000003814697266, 2.0077350004754635e-07, 4.274869918823242, 38.0000076)
    b = Grasp(40.0, 40.0, 0.0, 4.0, 38.0)
    assert polygon_iou(a.corners(), b.corners()) == pytest.approx(4.0 / 4.274869918823242, abs=1e-5)


def test_the_per_frame_prepared_truths_give_polygon_ious_iou() -> None:
    """score_frame prepares each ground truth once (hull, area, bounding box) and compares every
    hypothesis with it: the same IoU as the general polygon_iou, to rounding, on annotated-looking
    (not exactly rectangular) quadrilaterals, touching, nested and far-apart ones included."""
    from graspbag.core.metric import _Truth

    rng = np.random.default_rng(0)
    overlapping = 0
    for _ in range(3000):
        x, y, x2, y2 = rng.uniform(0, 100, 4)
        g = Grasp(x, y, rng.uniform(-3, 3), rng.uniform(0, 40), rng.uniform(0, 60))
        truth = Grasp(x2, y2, rng.uniform(-3, 3), rng.uniform(1, 50), rng.uniform(1, 50)).corners()
        truth = truth + rng.normal(0, 1.5, truth.shape)
        want = polygon_iou(g.corners(), truth)
        assert _Truth.of(truth).iou(g.corner_list()) == pytest.approx(want, abs=1e-12)
        overlapping += want > 0
    assert overlapping > 300
    inner = Grasp(50, 50, 0.3, 10, 20)
    outer = Grasp(50, 50, 0.3, 30, 40)
    assert _Truth.of(outer.corners()).iou(inner.corner_list()) == pytest.approx(200 / 1200)
