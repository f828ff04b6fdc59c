"""Properties where one example per case is not enough: the rectangle metric's invariances, the
ranking's indifference to the order of the heads, compare's agreement of a run with itself, and the
baseline written and read back. (Grasp ↔ rectangle ↔ belief map round trips, exact against rasterised
IoU and Affine composition and inversion are in test_grasp, test_beliefmaps, test_metric and
test_transforms.)"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from graspbag.core.beliefmaps import render_map_grasp
from graspbag.core.grasp import Grasp, angle_difference
from graspbag.core.metric import is_correct, polygon_iou
from graspbag.core.ranking import rank_maps
from graspbag.core.transforms import Affine

grasps = st.builds(
    Grasp,
    x_px=st.floats(10, 118),
    y_px=st.floats(10, 118),
    theta_rad=st.floats(-math.pi / 2, math.pi / 2),
    h_px=st.floats(4, 30),
    w_px=st.floats(6, 50),
)
moves = st.tuples(st.floats(-500, 500), st.floats(-500, 500), st.floats(-math.pi, math.pi))


def _moved(g: Grasp, t: Affine) -> Grasp:
    return Grasp.from_corners(t.apply(g.corners()))


@given(grasps, grasps, moves)
def test_the_metric_is_invariant_to_moving_both_rectangles(
    a: Grasp, b: Grasp, move: tuple[float, float, float]
) -> None:
    """Translation and rotation of prediction and truth together change neither IoU nor the verdict."""
    dx, dy, angle = move
    t = Affine.similarity(angle_rad=angle, centre=(64.0, 64.0), shift=(64.0 + dx, 64.0 + dy))
    ma, mb = _moved(a, t), _moved(b, t)
    assert abs(polygon_iou(ma.corners(), mb.corners()) - polygon_iou(a.corners(), b.corners())) < 1e-6
    margin = abs(polygon_iou(a.corners(), b.corners()) - 0.25)
    if margin > 1e-6:  # away from the IoU threshold (float rounding of the moved corners)
        assert is_correct(ma, [mb.corners()]) == is_correct(a, [b.corners()])


@given(grasps, grasps, st.integers(0, 3), st.booleans())
def test_the_metric_is_invariant_to_the_truths_vertex_order(
    a: Grasp, b: Grasp, shift: int, reverse: bool
) -> None:
    """The IoU to any order of the vertices; the verdict to every order that keeps which edges are the
    gripper plates (Cornell's first edge is one: a start two vertices on, or the reverse order). A start
    one vertex on makes the other edges the plates: the truth is the grasp turned by 90 degrees."""
    truth = np.roll(b.corners(), shift, axis=0)
    if reverse:
        truth = truth[::-1]
    assert abs(polygon_iou(a.corners(), truth) - polygon_iou(a.corners(), b.corners())) < 1e-12
    if shift % 2 == 0:
        assert is_correct(a, [truth]) == is_correct(a, [b.corners()])
    else:
        turned = Grasp.from_corners(truth)
        assert abs(turned.w_px - b.h_px) < 1e-6 and abs(turned.h_px - b.w_px) < 1e-6


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(grasps, min_size=2, max_size=5), st.randoms(use_true_random=False), st.integers(0, 2**32 - 1))
def test_ranking_does_not_depend_on_the_order_of_the_heads(hyps: list[Grasp], rnd: object, seed: int) -> None:
    rng = np.random.default_rng(seed)
    maps = np.stack([render_map_grasp(g) + rng.normal(0, 0.01, (128, 128)) for g in hyps]).astype(np.float32)
    perm = list(range(len(hyps)))
    rnd.shuffle(perm)  # type: ignore[attr-defined]
    a, b = rank_maps(maps[None]), rank_maps(maps[perm][None])
    # head i of the shuffled batch is head perm[i] of the original: the same scores, the same validity
    np.testing.assert_allclose(b.template[0], a.template[0][perm], rtol=1e-9, atol=1e-12)
    assert (b.reason[0] == a.reason[0][perm]).all()
    # the same scores in rank order (heads of equal score may trade places: the sort is stable)
    np.testing.assert_allclose(b.template[0][b.order[0]], a.template[0][a.order[0]], rtol=1e-9, atol=1e-12)


def _side(frames: dict[tuple[str, int], Grasp | None], path: Path) -> object:
    from graspbag.review.compare import Frame, Side

    return Side(
        path,
        {k: Frame(g, "" if g else "too wide", int(g is not None)) for k, g in frames.items()},
        {"precision": "fp32", "model_label": "test"},
        {},
    )


frame_sets = st.dictionaries(
    st.tuples(st.sampled_from(["/cam", "/a/b", "c"]), st.integers(0, 2**62)),
    st.one_of(st.none(), grasps),
    min_size=1,
    max_size=12,
)


@settings(max_examples=40, deadline=None)
@given(frame_sets)
def test_a_run_compared_with_itself_agrees_everywhere(frames: dict[tuple[str, int], Grasp | None]) -> None:
    from graspbag.review.compare import compare

    side = _side(frames, Path("a.mcap"))
    c = compare([side], [side])  # type: ignore[list-item]
    assert c.overall.report()["top1_agreement"] == 1.0 and not c.disagreements


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frames=frame_sets)
def test_a_baseline_written_and_read_back_keeps_every_frame(
    frames: dict[tuple[str, int], Grasp | None], tmp_path: Path
) -> None:
    from graspbag.review.compare import baseline_of, compare, dump_baseline, load_sides

    side = _side(frames, Path("a.mcap"))
    path = tmp_path / "b.json"
    path.write_text(dump_baseline(baseline_of([side])))  # type: ignore[list-item]
    [back] = load_sides(path)
    assert back.frames.keys() == side.frames.keys()  # type: ignore[attr-defined]
    for key, f in back.frames.items():
        g = frames[key]
        assert (f.top is None) == (g is None) and f.n_valid == int(g is not None)
        if g is not None and f.top is not None:
            assert abs(f.top.x_px - g.x_px) <= 0.005 and abs(f.top.w_px - g.w_px) <= 0.005
            assert angle_difference(f.top.theta_rad, g.theta_rad) <= 5e-5  # pi-periodic
    assert compare([back], [side]).overall.report()["top1_agreement"] == 1.0  # type: ignore[list-item]


@settings(max_examples=200, deadline=None)
@given(
    st.integers(2, 90),
    st.integers(2, 90),
    st.integers(1, 600),
    st.sampled_from(["blob", "uniform", "sparse", "wide", "no mass", "constant", "huge"]),
    st.integers(0, 2**32 - 1),
)
def test_the_selection_is_the_k_strongest_whatever_the_map(
    height: int, width: int, k: int, kind: str, seed: int
) -> None:
    """The selection's level search and its blocks (short ones where 32 does not divide the map) give
    the k strongest pixels of the map read as mass (ties: the first), on maps of every kind."""
    from graspbag.core import gmmfit

    rng = np.random.default_rng(seed)
    hw, k = height * width, min(k, height * width)
    yy, xx = np.mgrid[0:height, 0:width]
    maps = {
        "blob": lambda: (
            np.exp(-((xx - rng.uniform(0, width)) ** 2 + (yy - rng.uniform(0, height)) ** 2) / 18.0)
            + rng.uniform(0, 1e-3, (height, width))
        ),
        "uniform": lambda: rng.uniform(0, 1, hw),
        "sparse": lambda: np.where(rng.random(hw) < 0.01, rng.uniform(0, 1, hw), 0.0),
        "wide": lambda: np.exp(rng.uniform(-150, 0, hw)),  # more binades than the histogram's bins
        "no mass": lambda: np.where(rng.random(hw) < 0.5, np.nan, -rng.uniform(0, 1, hw)),
        "constant": lambda: np.full(hw, 0.25),
        "huge": lambda: rng.uniform(0, 3e38, hw),
    }
    vals = np.asarray(maps[kind](), dtype=np.float32).reshape(1, hw)
    x, y, w, w_top = (np.empty((1, k)) for _ in range(4))
    near2, counts, stats = np.empty((1, k), dtype=np.bool_), np.empty(1, dtype=np.int64), np.empty((1, 3))
    gmmfit.select_points(vals, width, k, 0.1, 4.0, x, y, w, w_top, near2, counts, stats)
    clean = gmmfit.clean_maps(vals)[0]
    order = np.lexsort((np.arange(hw), -clean.astype(np.float64)))
    got = (y[0] * width + x[0]).astype(int)
    assert set(got.tolist()) == set(order[:k].tolist()) and got[0] == order[0]
    assert stats[0, gmmfit.PEAK] == clean.max()
