"""The learned score: its features, its regression, its place in the ranking, and the way a model
carries it (``graspbag export --learn-ranking``) into run and evaluate."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from graspbag.core.learned import FEATURES, LearnedRanker, features, fit
from graspbag.core.ranking import RankingConfig, Score, learned_features, rank_maps, score_values
from graspbag.errors import ConfigError
from tests.helpers import FIXTURES, graspbag_run, invoke

AGREEMENT = FEATURES.index("agreement")


def _only(feature: str, weight: float = 1.0) -> LearnedRanker:
    """A ranker that looks at one feature (unit mean and scale)."""
    n = len(FEATURES)
    w = [weight if f == feature else 0.0 for f in FEATURES]
    return LearnedRanker((0.0,) * n, (1.0,) * n, tuple(w), 0.0)


def test_fit_finds_the_feature_that_tells_right_from_wrong() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(4000, len(FEATURES)))
    y = x[:, AGREEMENT] + 0.3 * rng.normal(size=4000) > 0.8  # few right, as in a frame
    ranker = fit(x, y, trained_on="test")
    w = np.abs(ranker.weights)
    assert int(np.argmax(w)) == AGREEMENT and w[AGREEMENT] > 5 * np.delete(w, AGREEMENT).max()
    p = ranker.logit(x) > 0
    assert (p == y).mean() > 0.9
    again = LearnedRanker.from_dict(json.loads(json.dumps(ranker.as_dict())))
    np.testing.assert_allclose(again.logit(x), ranker.logit(x), atol=1e-4)
    assert again.examples == 4000 and again.trained_on == "test"


def test_the_listwise_fit_learns_what_picks_the_right_one_within_a_frame() -> None:
    """Frames differ in level (every feature shifted per frame); within a frame the right hypothesis is
    the one with the most agreement. Fitted per frame, the regression picks it in almost every frame."""
    rng = np.random.default_rng(1)
    frames, k = 400, 8
    x = rng.normal(size=(frames, k, len(FEATURES))) + rng.normal(scale=3.0, size=(frames, 1, len(FEATURES)))
    right = np.zeros((frames, k), bool)
    right[np.arange(frames), np.argmax(x[..., AGREEMENT], axis=1)] = True
    ids = np.repeat(np.arange(frames), k)
    ranker = fit(x.reshape(-1, len(FEATURES)), right.reshape(-1), ids)
    picked = np.argmax(ranker.logit(x), axis=1)
    assert right[np.arange(frames), picked].mean() > 0.95
    assert int(np.argmax(np.abs(ranker.weights))) == AGREEMENT


def test_fit_needs_both_kinds_of_example() -> None:
    with pytest.raises(ConfigError, match="right and wrong hypotheses both"):
        fit(np.zeros((5, len(FEATURES))), np.ones(5, bool))


def test_a_ranking_of_other_features_or_values_is_refused() -> None:
    record = _only("template").as_dict()
    with pytest.raises(ConfigError, match="learn it again"):
        LearnedRanker.from_dict({**record, "features": ["template", "nll"]})
    with pytest.raises(ConfigError, match="finite"):
        LearnedRanker.from_dict({**record, "bias": float("nan")})
    with pytest.raises(ConfigError, match="not a learned ranking record"):
        LearnedRanker.from_dict({"mean": [0.0]})


def test_agreement_counts_the_other_valid_hypotheses_on_the_same_grasp() -> None:
    g = np.array(
        [[[30, 30, 0.1, 4, 10], [30.5, 30, 0.1, 4, 10], [10, 50, 1.2, 4, 10], [30, 30, 0.1, 4, 10]]], float
    )
    valid = np.array([[True, True, True, False]])
    k = g.shape[1]
    ones = np.ones((1, k))
    f = features(ones, ones, ones * 0.2, g, ones * 0.1, np.full((1, k, 2), 0.5), valid)
    agree = f[0, :, AGREEMENT] * (k - 1)
    assert agree[0] == pytest.approx(agree[1]) and 0.9 < agree[0] <= 1.0  # each other, almost exactly
    assert agree[2] == pytest.approx(0.0, abs=1e-6)  # nothing lands on it
    assert np.all(f[0, 3] == 0)  # an invalid hypothesis has no features (it never ranks by them)
    assert f.shape == (1, k, len(FEATURES)) and np.isfinite(f).all()


def _maps() -> np.ndarray:
    from graspbag.core.beliefmaps import BeliefMapConfig, render_map_grasp
    from graspbag.core.grasp import Grasp

    cfg = BeliefMapConfig(map_px=64, crop_px=64)
    grasps = [Grasp(20, 20, 0.0, 6, 14), Grasp(44, 44, 0.0, 6, 14), Grasp(44.5, 44, 0.0, 6, 14)]
    return np.stack([render_map_grasp(g, cfg) for g in grasps])[None].astype(np.float32)


def test_rank_maps_ranks_by_the_learned_score() -> None:
    maps = _maps()
    plain = rank_maps(maps, RankingConfig())
    ranking = RankingConfig(score=Score.LEARNED, learned=_only("agreement"))
    learned = rank_maps(maps, ranking)
    np.testing.assert_array_equal(plain.template, learned.template)  # the fits do not depend on the score
    want = -ranking.learned.logit(learned_features(plain))  # type: ignore[union-attr]
    assert learned.order[0].tolist() == np.argsort(want[0], kind="stable").tolist()
    assert learned.order[0, 0] in (1, 2) and learned.order[0, 2] == 0  # the agreeing pair first
    np.testing.assert_array_equal(score_values(Score.LEARNED, plain, ranking), want)
    record: Any = ranking.as_dict()["learned"]
    assert record["weights"][AGREEMENT] == 1.0  # it goes into the metadata


def test_the_learned_score_without_a_ranking_says_how_to_get_one() -> None:
    with pytest.raises(ConfigError, match="export CKPT -o OUT --learn-ranking"):
        rank_maps(_maps(), RankingConfig(score=Score.LEARNED))


@pytest.mark.slow
def test_export_learns_a_ranking_that_evaluate_and_run_use(tmp_path: Path) -> None:
    """On the demo model and a small synthetic set: the ranking is learned, carried, reported by
    evaluate (top-1 under it), and run ranks with it when asked; a model without one refuses."""
    from graspbag.datasets.synth import SynthConfig, generate

    data = tmp_path / "synth"
    generate(data, SynthConfig(objects_per_class=1, views=2, seed=5))
    model = tmp_path / "demo-learned.pt"
    done = invoke("export", "demo", "-o", model, "--learn-ranking", data, "--learn-images", "16")
    assert done.exit_code == 0, done.output
    assert "learned ranking:" in done.output and "wrong hypotheses of 16 images" in done.output
    from graspbag.model.checkpoint import load_checkpoint

    ckpt = load_checkpoint(model)
    assert ckpt.learned_ranking is not None and ckpt.learned_ranking.examples > 0
    assert ckpt.ranking(RankingConfig()).learned == ckpt.learned_ranking

    report = tmp_path / "eval.json"
    done = invoke("evaluate", data, "--model", model, "--whole", "--device", "cpu", "--json", report)
    assert done.exit_code == 0, done.output
    assert "top-1 (learned)" in done.output
    assert "learned" in json.loads(report.read_text())["mean"]["top1_by_score"]

    result, _ = graspbag_run(
        FIXTURES / "foxglove_json.mcap", tmp_path / "o.mcap", model, "--score", "learned"
    )
    assert result.exit_code == 0, result.output
    from graspbag.io.outputs import run_metadata

    ranking = json.loads(run_metadata(tmp_path / "o.mcap")["graspbag.run"]["ranking"])
    assert ranking["score"] == "learned" and ranking["learned"]["examples"] == ckpt.learned_ranking.examples

    result, _ = graspbag_run(
        FIXTURES / "foxglove_json.mcap", tmp_path / "p.mcap", "demo", "--score", "learned"
    )
    assert result.exit_code == 1 and "needs a model that carries a learned ranking" in result.output
