from __future__ import annotations

import numpy as np
import pytest

from graspbag.core.beliefmaps import render_map_grasp
from graspbag.core.grasp import Grasp
from graspbag.core.ranking import NoGrasp, RankingConfig, Score, rank_maps
from graspbag.core.transforms import Affine
from graspbag.errors import ConfigError


def gaussian(mean: tuple[float, float], cov: np.ndarray, n: int = 128) -> np.ndarray:
    ys, xs = np.mgrid[0:n, 0:n].astype(np.float64)
    d = np.stack([xs - mean[0], ys - mean[1]], -1)
    inv = np.linalg.inv(cov)
    out: np.ndarray = np.exp(-0.5 * np.einsum("...i,ij,...j->...", d, inv, d))
    return out


def batch(*maps: np.ndarray) -> np.ndarray:
    return np.stack(maps).astype(np.float32)[None]


def grasp_map(g: Grasp, amplitude: float = 1.0) -> np.ndarray:
    return render_map_grasp(g) * amplitude


def test_em_recovers_means_and_covariances_with_noise() -> None:
    rng = np.random.default_rng(7)
    cov1 = np.array([[6.0, 2.0], [2.0, 3.0]])
    cov2 = np.array([[2.5, -1.0], [-1.0, 5.0]])
    clean = gaussian((40.3, 60.7), cov1) + 0.8 * gaussian((80.6, 55.2), cov2)
    noisy = clean + rng.normal(0, 0.02, clean.shape)
    r = rank_maps(batch(noisy))
    assert r.reason[0, 0] == NoGrasp.VALID
    means = r.means[0, 0]
    assert np.allclose(means[0], (40.3, 60.7), atol=0.1)
    assert np.allclose(means[1], (80.6, 55.2), atol=0.1)
    assert np.allclose(r.covariances[0, 0, 0], cov1, rtol=0.1, atol=0.2)
    assert np.allclose(r.covariances[0, 0, 1], cov2, rtol=0.1, atol=0.2)
    assert r.converged.all()


def test_no_grasp_reasons() -> None:
    rng = np.random.default_rng(0)
    one_blob = gaussian((64, 64), np.diag([30.0, 4.0]))
    empty = np.zeros((128, 128))
    noise = rng.uniform(0, 1, (128, 128))
    touching = grasp_map(Grasp(64, 64, 0.0, 10, 1.0))
    r = rank_maps(batch(one_blob, empty, noise, touching))
    assert NoGrasp(int(r.reason[0, 0])) is NoGrasp.ONE_BLOB
    assert NoGrasp(int(r.reason[0, 1])) is NoGrasp.EMPTY
    assert NoGrasp(int(r.reason[0, 2])) is NoGrasp.DIFFUSE
    assert NoGrasp(int(r.reason[0, 3])) in (NoGrasp.ONE_BLOB, NoGrasp.TOO_CLOSE)
    assert not r.valid.any()
    assert np.isnan(r.grasp_map).all()
    assert all(h.grasp is None and not h.valid for h in r.hypotheses(0))


def test_noisy_but_honest_grasp_still_decodes() -> None:
    rng = np.random.default_rng(1)
    g = Grasp(60, 70, 0.5, 12, 30)
    m = grasp_map(g, 0.7) + rng.normal(0, 0.03, (128, 128))
    h = rank_maps(batch(m)).hypotheses(0)[0]
    assert h.grasp is not None
    assert (h.grasp.x_px, h.grasp.y_px, h.grasp.w_px) == pytest.approx((60, 70, 30), abs=0.5)


def test_ranking_puts_clean_before_noisy_and_invalid_last() -> None:
    rng = np.random.default_rng(2)
    g = Grasp(64, 64, 0.2, 10, 30)
    clean = grasp_map(g)
    noisy = clean + rng.normal(0, 0.04, clean.shape)
    smeared = render_map_grasp(g) * 0.5 + 0.5 * gaussian((64, 64), np.diag([60.0, 60.0]))
    invalid = np.zeros_like(clean)
    r = rank_maps(batch(invalid, noisy, clean, smeared))
    assert r.reason[0].tolist() == [NoGrasp.EMPTY, NoGrasp.VALID, NoGrasp.VALID, NoGrasp.ONE_BLOB]
    assert r.order[0].tolist() == [2, 1, 0, 3]  # invalid ones last, in head order
    assert r.nll[0, 2] < r.nll[0, 1]
    hyps = r.hypotheses(0)
    assert [h.rank for h in hyps] == [0, 1, 2, 3]
    assert [h.valid for h in hyps] == [True, True, False, False]


def test_ranking_ignores_input_order_and_batching() -> None:
    rng = np.random.default_rng(3)
    maps = [
        grasp_map(
            Grasp(
                rng.uniform(40, 90),
                rng.uniform(40, 90),
                rng.uniform(-1.5, 1.5),
                rng.uniform(5, 15),
                rng.uniform(15, 40),
            ),
            rng.uniform(0.5, 1),
        )
        + rng.normal(0, 0.01, (128, 128))
        for _ in range(6)
    ]
    r = rank_maps(batch(*maps))
    perm = [4, 2, 0, 5, 1, 3]
    rp = rank_maps(batch(*[maps[i] for i in perm]))
    assert [perm[i] for i in rp.order[0]] == r.order[0].tolist()
    assert np.allclose(rp.nll[0], r.nll[0][perm], atol=1e-4)
    # Two frames in one batch give what each gives alone.
    both = np.concatenate([batch(*maps[:3]), batch(*maps[3:])])
    rb = rank_maps(both)
    alone = rank_maps(batch(*maps[3:]))
    assert np.allclose(rb.grasp_map[1], alone.grasp_map[0], atol=1e-3)
    assert rb.order[1].tolist() == alone.order[0].tolist()


def test_deterministic() -> None:
    rng = np.random.default_rng(4)
    m = rng.uniform(0, 1, (2, 3, 128, 128)).astype(np.float32)
    a, b = rank_maps(m), rank_maps(m)
    assert np.array_equal(a.nll, b.nll) and np.array_equal(a.order, b.order)


def test_peak_score_ranks_by_amplitude() -> None:
    maps = [grasp_map(Grasp(64, 64, 0, 10, 30), a) for a in (0.3, 0.9, 0.6)]
    r = rank_maps(batch(*maps), RankingConfig(score=Score.PEAK))
    assert r.order[0].tolist() == [1, 2, 0]


def test_grasps_come_back_in_image_pixels() -> None:
    t = Affine.centre_crop(640, 480, 350, 128)
    g = Grasp(320, 240, 0.3, 25, 60)
    m = render_map_grasp(t.apply_grasp(g))
    r = rank_maps(batch(m))
    out = r.grasps_image(t.inverse())[0, 0]
    assert out[:2] == pytest.approx((320, 240), abs=0.2)
    assert out[4] == pytest.approx(60, abs=0.3)
    assert out[2] == pytest.approx(0.3, abs=0.01)


def test_bad_shapes_and_configs() -> None:
    with pytest.raises(ValueError, match=r"\(B, M, H, W\)"):
        rank_maps(np.zeros((3, 128, 128)))
    with pytest.raises(ConfigError, match="top_k"):
        RankingConfig(top_k=3)
    with pytest.raises(ConfigError, match="binarise_rel"):
        RankingConfig(binarise_rel=1.5)
    assert RankingConfig().as_dict()["score"] == "template"


def test_same_answers_from_a_tensor_on_every_device() -> None:
    """The engine hands over a tensor (on the CPU, or on CUDA where there is one)."""
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(5)
    maps = batch(
        *[grasp_map(Grasp(64, 60, 0.4, 12, 30 + 5 * i)) + rng.normal(0, 0.01, (128, 128)) for i in range(4)]
    )
    cpu = rank_maps(maps)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for device in devices:
        got = rank_maps(torch.from_numpy(maps).to(device))
        assert np.allclose(cpu.grasp_map, got.grasp_map, atol=1e-2), device
        assert cpu.order.tolist() == got.order.tolist(), device


def test_garbage_maps_never_give_a_non_finite_grasp() -> None:
    rng = np.random.default_rng(9)
    kinds = [
        rng.normal(0, 1, (128, 128)),  # negative values (a network's raw output)
        np.full((128, 128), 1e-30),  # almost no mass
        np.pad(np.ones((1, 1)), ((64, 63), (64, 63))),  # one pixel
        np.pad(np.ones((1, 2)), ((64, 63), (20, 106))),  # two pixels, side by side
        np.where(rng.uniform(size=(128, 128)) > 0.999, 1.0, 0.0),  # sparse specks
        np.full((128, 128), np.nan),
    ]
    r = rank_maps(batch(*kinds))
    for h in r.hypotheses(0):
        assert h.grasp is None or all(np.isfinite([h.grasp.x_px, h.grasp.y_px, h.grasp.h_px, h.grasp.w_px]))
    assert np.isfinite(r.grasp_map[r.valid]).all()


def test_template_score_prefers_the_trained_shape_where_nll_prefers_tight_blobs() -> None:
    from graspbag.core.beliefmaps import BeliefMapConfig

    g = Grasp(64, 64, 0.3, 12, 30)
    trained = render_map_grasp(g, BeliefMapConfig(sigma_across_px=1.5))
    too_thin = render_map_grasp(g, BeliefMapConfig(sigma_across_px=0.6))
    maps = batch(too_thin, trained)
    by_template = rank_maps(maps, RankingConfig(score=Score.TEMPLATE, template_sigma_across_px=1.5))
    by_nll = rank_maps(maps, RankingConfig(score=Score.NLL))
    assert by_template.template[0, 1] < 1e-3 < by_template.template[0, 0]
    assert by_template.order[0].tolist() == [1, 0]
    assert by_nll.order[0].tolist() == [0, 1]
    assert by_template.hypotheses(0)[0].template == pytest.approx(float(by_template.template[0, 1]))


def test_the_too_wide_gate() -> None:
    """A clean grasp 30 map px wide is valid without the gate, "too wide" with a 20 px gate, and ranks
    after the narrower hypothesis of the same frame."""
    maps = batch(grasp_map(Grasp(64, 64, 0.3, 12, 30)), grasp_map(Grasp(60, 70, -0.4, 12, 14), 0.9))
    free = rank_maps(maps).hypotheses(0)
    assert all(h.valid for h in free) and {round(h.grasp.w_px) for h in free if h.grasp} == {30, 14}
    gated = rank_maps(maps, RankingConfig(max_opening_px=20.0)).hypotheses(0)
    assert [h.index for h in gated] == [1, 0]
    assert (
        gated[1].reason is NoGrasp.TOO_WIDE and gated[1].reason.label == "too wide" and gated[1].grasp is None
    )
    with pytest.raises(ConfigError, match="max_opening_px must be > 0"):
        RankingConfig(max_opening_px=0.0)


@pytest.mark.parametrize("gain", [2.0**20, 1e30, 3e37])
def test_a_map_of_any_magnitude_ranks_as_its_shape_does(gain: float) -> None:
    """The fit sees relative weights: a map scaled by a large factor (no network's output, but any
    float32 is a map) gives the same reasons, order and grasps, not an overflow of float32 sums."""
    rng = np.random.default_rng(5)
    maps = np.stack(
        [
            grasp_map(Grasp(rng.uniform(40, 90), rng.uniform(40, 90), rng.uniform(-1.5, 1.5), 10, 30))
            + rng.normal(0, 0.02, (128, 128))
            for _ in range(6)
        ]
    ).astype(np.float32)[None]
    plain, scaled = rank_maps(maps), rank_maps(maps * np.float32(gain))
    assert np.array_equal(plain.reason, scaled.reason) and np.array_equal(plain.order, scaled.order)
    valid = plain.valid
    assert valid.any()
    assert np.allclose(plain.grasp_map[valid], scaled.grasp_map[valid], atol=1e-4)
    assert np.allclose(plain.template[valid], scaled.template[valid], atol=1e-5)


def test_the_local_score_does_not_hold_faint_mass_elsewhere_against_a_hypothesis() -> None:
    """Score.LOCAL: the template misfit with the map's energy over the fitted pixels only. A clean belief
    map scores alike both ways; faint noise over the whole map raises the template misfit of a grasp
    whose shape is right, not its local one; and the local score ranks by it."""
    g = Grasp(64.0, 64.0, 0.3, 12.0, 20.0)
    clean = grasp_map(g)
    faint = clean + np.random.default_rng(0).uniform(0.0, 0.02, clean.shape).astype(np.float32)
    r = rank_maps(batch(clean, faint), RankingConfig(score=Score.LOCAL))
    assert r.valid.all() and r.template_local is not None
    # a clean map's energy is in its top pixels
    assert r.template_local[0, 0] == pytest.approx(r.template[0, 0], abs=1e-3)
    assert r.template[0, 1] > r.template[0, 0] + 0.02  # the faint mass counts against it
    assert r.template_local[0, 1] == pytest.approx(r.template_local[0, 0], abs=5e-3)  # not here
    # the right shape under faint mass against a clean map of too thin plates: the scores disagree
    from graspbag.core.beliefmaps import BeliefMapConfig

    thin = render_map_grasp(g, BeliefMapConfig(sigma_across_px=1.2))
    maps = batch(faint, thin)
    assert rank_maps(maps, RankingConfig(score=Score.TEMPLATE)).order[0].tolist() == [1, 0]
    assert rank_maps(maps, RankingConfig(score=Score.LOCAL)).order[0].tolist() == [0, 1]


def test_a_frame_with_no_grasp_is_fitted_again_about_each_maps_peak() -> None:
    # a head that holds two grasps: one two-blob fit spread over four plates decodes to no grasp
    weak, strong = Grasp(30, 40, 0.3, 8, 14), Grasp(90, 85, -0.9, 8, 14)
    two = np.maximum(0.7 * grasp_map(weak), grasp_map(strong))
    plain = rank_maps(batch(two), RankingConfig(max_opening_px=30))
    assert plain.reason[0, 0] == NoGrasp.DEGENERATE
    refit = rank_maps(batch(two), RankingConfig(max_opening_px=30, refit_no_grasp=True))
    assert refit.reason[0, 0] == NoGrasp.VALID  # the strongest grasp, the other outside the disc
    assert np.allclose(refit.grasp_map[0, 0, [0, 1, 2, 4]], (90, 85, -0.9, 14), atol=0.05)
    no_gate = rank_maps(batch(two), RankingConfig(refit_no_grasp=True))  # the disc: half the map
    assert no_gate.reason[0, 0] == NoGrasp.VALID
    # a frame with one valid hypothesis keeps every fit as it was, the two-grasp head's included
    mixed = batch(two, grasp_map(weak))
    a, b = (
        rank_maps(mixed, RankingConfig(max_opening_px=30)),
        rank_maps(mixed, RankingConfig(max_opening_px=30, refit_no_grasp=True)),
    )
    assert a.reason.tolist() == b.reason.tolist() == [[NoGrasp.DEGENERATE, NoGrasp.VALID]]
    assert np.array_equal(a.template, b.template) and np.array_equal(a.order, b.order)
    # a frame the refit finds nothing in keeps its own fits and reasons: a too-wide grasp stays too wide
    wide = batch(grasp_map(Grasp(64, 64, 0.2, 8, 50)))
    kept = rank_maps(wide, RankingConfig(max_opening_px=30, refit_no_grasp=True))
    assert kept.reason[0, 0] == NoGrasp.TOO_WIDE
    # an empty frame is not fitted again: nothing a disc keeps can reach the peak an empty map lacks
    blank = rank_maps(batch(np.zeros((128, 128))), RankingConfig(refit_no_grasp=True))
    assert blank.reason[0, 0] == NoGrasp.EMPTY
    assert RankingConfig(refit_no_grasp=True).as_dict()["refit_no_grasp"] is True  # into run metadata
