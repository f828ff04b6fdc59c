"""The compiled kernels of the ranking against plain numpy: the point selection, exp and log, the codes."""

from __future__ import annotations

import ctypes
import math

import numpy as np
import pytest

from graspbag.core import gmmdecode, gmmfit
from graspbag.core.ranking import NoGrasp


def test_no_grasp_codes_are_the_kernels_codes() -> None:
    for reason in NoGrasp:
        assert getattr(gmmdecode, reason.name) == reason.value


@pytest.mark.parametrize("k", [16, 100, 4096])
def test_selection_is_the_k_strongest_with_ties_in_pixel_order(k: int) -> None:
    rng = np.random.default_rng(k)
    vals = rng.uniform(0, 1, (3, 64 * 64)).astype(np.float32)
    vals[0, ::7] = 0.5  # many ties
    vals[1] = np.round(vals[1] * 8) / 8  # ties everywhere, the lowest bin shared
    vals[2] = 0.0  # an empty map
    n, fit_rel = len(vals), 0.1
    x, y, w, w_top = (np.empty((n, k)) for _ in range(4))
    near2, counts, stats = np.empty((n, k), dtype=np.bool_), np.empty(n, dtype=np.int64), np.empty((n, 3))
    gmmfit.select_points(vals, 64, k, fit_rel, 4.0, x, y, w, w_top, near2, counts, stats)
    for i in range(n):
        order = np.lexsort((np.arange(64 * 64), -vals[i].astype(np.float64)))  # strongest, then first
        want = set(order[:k].tolist())
        got = (y[i] * 64 + x[i]).astype(int)
        assert set(got.tolist()) == want and len(set(got.tolist())) == k
        assert got[0] == order[0]  # the strongest first
        peak = float(vals[i].max())
        fitted = w_top[i] >= fit_rel * peak
        assert fitted[: counts[i]].all() and not fitted[counts[i] :].any()
        assert (np.diff(got[1 : counts[i]]) > 0).all() and (np.diff(got[counts[i] :]) > 0).all()
        assert np.array_equal(w[i], np.where(fitted, w_top[i], 0.0))
        assert stats[i, gmmfit.PEAK] == peak
        assert stats[i, gmmfit.TOTAL] == pytest.approx(max(w[i].sum(), 1e-12), rel=1e-12)
        energy = float(np.square(vals[i].astype(np.float64)).sum())  # squared in float64
        assert stats[i, gmmfit.ENERGY] == pytest.approx(energy, rel=1e-12)


def _blob_maps(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Maps as networks make them: two blobs over a faint background, at scales from 1e-30 to 1e30, one
    spanning more binades than the selection's bins, one with every kind of value that is no mass."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    maps = []
    for scale in (1.0, 1e-30, 1e30, 3e-3):
        m = np.zeros((height, width))
        for _ in range(2):
            cx, cy, s = rng.uniform(0, width), rng.uniform(0, height), rng.uniform(1.5, 6)
            m += rng.uniform(0.3, 1) * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))
        m += rng.uniform(0, 1e-3, m.shape)
        maps.append(m * scale)
    wide = np.exp(rng.uniform(-100, 0, (height, width)))  # 144 binades: many pixels in the lowest bin
    maps.append(wide)
    bad = maps[0].copy()
    flat = bad.reshape(-1)
    flat[rng.choice(flat.size, 40, replace=False)] = [np.nan, -np.inf, np.inf, -0.0, -1.0] * 8
    flat[int(np.argmax(flat))] = np.nan  # the peak is no mass: the next strongest is
    maps.append(bad)
    return np.stack(maps).reshape(len(maps), -1).astype(np.float32)


@pytest.mark.parametrize(("height", "width"), [(128, 128), (37, 50), (9, 7)])
@pytest.mark.parametrize("k", [16, 512])
def test_selection_of_network_like_maps_is_the_k_strongest_read_as_mass(
    height: int, width: int, k: int
) -> None:
    """Blocks searched from a level, blocks that do not divide the map, values that are no mass (read as
    +0, with no copy): the same points as the k strongest of the cleaned maps."""
    rng = np.random.default_rng(height * k)
    vals = _blob_maps(rng, height, width)
    n, hw, k = len(vals), height * width, min(k, height * width)
    clean = gmmfit.clean_maps(vals)
    outs = []
    for maps in (vals, clean):
        x, y, w, w_top = (np.empty((n, k)) for _ in range(4))
        near2, counts, stats = np.empty((n, k), dtype=np.bool_), np.empty(n, dtype=np.int64), np.empty((n, 3))
        gmmfit.select_points(maps, width, k, 0.1, 4.0, x, y, w, w_top, near2, counts, stats)
        outs.append((x, y, w, w_top, near2, counts, stats))
    for a, b in zip(*outs, strict=True):
        assert np.array_equal(a, b)  # read as mass: the cleaned maps' points, bit for bit
    x, y, _, w_top, _, _, stats = outs[0]
    for i in range(n):
        order = np.lexsort((np.arange(hw), -clean[i].astype(np.float64)))
        got = (y[i] * width + x[i]).astype(int)
        assert set(got.tolist()) == set(order[:k].tolist()) and got[0] == order[0]
        assert np.array_equal(w_top[i], clean[i][got].astype(np.float64))
        assert stats[i, gmmfit.PEAK] == clean[i].max()
        energy = float(np.square(clean[i].astype(np.float64)).sum())
        assert stats[i, gmmfit.ENERGY] == pytest.approx(energy, rel=1e-12)


def test_the_e_steps_exp_and_log_match_libm_to_float32_precision() -> None:
    rng = np.random.default_rng(0)
    x = np.concatenate([np.linspace(-87, 88, 100_001), rng.uniform(-40, 15, 10_000)]).astype(np.float32)
    e = x.copy()
    gmmfit._exp_inplace(e)
    assert np.max(np.abs(e / np.exp(x.astype(np.float64)) - 1)) < 4e-7
    clamped = np.array([-1e6, -100.0, 100.0, 1e6], dtype=np.float32)
    gmmfit._exp_inplace(clamped)
    assert np.allclose(clamped, np.exp([-87.0, -87.0, 88.0, 88.0]), rtol=1e-6)
    v = np.concatenate(
        [np.exp(rng.uniform(-80, 80, 10_000)), [1.0, 2.0, math.sqrt(2), 0.5, 1e-37, 3e38]]
    ).astype(np.float32)
    lg = v.copy()
    gmmfit._log_inplace(lg)
    want = np.log(v.astype(np.float64))
    assert np.max(np.abs(lg - want)) < 2e-7 * np.max(np.abs(want)) + 2e-7


def test_the_kernels_refuse_what_they_cannot_read_safely() -> None:
    """The C code trusts its sizes: the wrappers check every shape, dtype and layout first."""
    n, k = 2, 16
    x, y, w, w_top = (np.empty((n, k)) for _ in range(4))
    near2, counts, stats = np.empty((n, k), dtype=np.bool_), np.empty(n, dtype=np.int64), np.empty((n, 3))
    good = np.ones((n, 64), dtype=np.float32)
    with pytest.raises(ValueError, match="width dividing"):
        gmmfit.select_points(good, 7, k, 0.1, 4.0, x, y, w, w_top, near2, counts, stats)
    with pytest.raises(ValueError, match="k <= 64"):
        gmmfit.select_points(good, 8, 65, 0.1, 4.0, x, y, w, w_top, near2, counts, stats)
    with pytest.raises(ValueError, match="x must be shaped"):
        gmmfit.select_points(good, 8, k, 0.1, 4.0, x[:, :8], y, w, w_top, near2, counts, stats)
    with pytest.raises(ctypes.ArgumentError):  # a float32 where float64 is needed
        gmmfit.select_points(good, 8, k, 0.1, 4.0, x.astype(np.float32), y, w, w_top, near2, counts, stats)
    with pytest.raises(ctypes.ArgumentError):  # not C-ordered
        gmmfit.select_points(np.asfortranarray(good), 8, k, 0.1, 4.0, x, y, w, w_top, near2, counts, stats)
    with pytest.raises(ValueError, match="out must be shaped"):
        gmmfit.fit_maps(x, y, w, counts, near2, np.ones(n), 1.0, 0.01, 1e-6, 10, True, np.empty((n, 3)))


def test_the_kernels_come_from_the_installed_library() -> None:
    """Built by the install (nothing compiles when graspbag runs): a shared library in the package."""
    from pathlib import Path

    from graspbag.core.native import library

    for module, sources in (
        ("graspbag.core._gmm", ("core/_gmm.c", "core/_gmmselect.c", "core/_gmm.h", "core/_native.h")),
        ("graspbag.run._heatmap", ("run/_heatmap.c", "core/_native.h")),
    ):
        path = Path(library(module)._name)
        assert path.suffix == ".so" and "graspbag" in path.parts, path
        for source in sources:
            c = Path(gmmfit.__file__).parents[1] / source
            if c.exists():  # a checkout: the library must be built from the sources there
                assert path.stat().st_mtime >= c.stat().st_mtime, (
                    f"{c} changed since {path.name}: pip install -e ."
                )


def test_cleaning_leaves_only_positive_finite_mass() -> None:
    """What the ranking fits: every value that is not positive and finite becomes +0.0 (never -0.0,
    which the selection's bit patterns would order below every pixel)."""
    raw = np.array([[0.5, -0.0, -1.0, np.nan, np.inf, -np.inf, 1e-40, 3.0e38]], dtype=np.float32)
    clean = gmmfit.clean_maps(raw)
    assert clean.shape == raw.shape and clean.dtype == np.float32
    assert clean.tolist() == [[0.5, 0.0, 0.0, 0.0, 0.0, 0.0, raw[0, 6], raw[0, 7]]]
    assert not np.signbit(clean).any()
