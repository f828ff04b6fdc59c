"""``graspbag bench ranking``: the GMM ranking's time per frame for each hypothesis count, on maps made
to look like a network's or (``--model``) on a model's own maps of generated frames at 1, 4 and 8
test-time views."""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from graspbag.bench.common import interleaved_median_ms, machine, median_ms, scene_frames


@dataclass(frozen=True, slots=True)
class RankingBench:
    """Per-frame GMM ranking time for each hypothesis count."""

    ms_per_frame: dict[int, float]
    iterations: dict[int, int]
    score_ms_per_frame: dict[str, dict[int, float]]  #: each score alone, on the fits already made
    batch_size: int
    map_px: int
    threads: int
    device: str
    noise: float

    def as_dict(self) -> dict[str, object]:
        return {
            "bench": "ranking",
            "ms_per_frame": {str(m): round(v, 4) for m, v in self.ms_per_frame.items()},
            "em_iterations": {str(m): v for m, v in self.iterations.items()},
            "score_ms_per_frame": {
                s: {str(m): round(v, 4) for m, v in each.items()}
                for s, each in self.score_ms_per_frame.items()
            },
            "batch_size": self.batch_size,
            "map_px": self.map_px,
            "threads": self.threads,
            "device": self.device,
            "noise": self.noise,
            "machine": machine(),
        }


def synthetic_predictions(
    batch: int, hypotheses: int, map_px: int, seed: int = 0, noise: float = 0.01
) -> np.ndarray:
    """Maps that look like network output: one random grasp per map plus Gaussian noise of std ``noise``."""
    from graspbag.core.beliefmaps import BeliefMapConfig, render_map_grasp
    from graspbag.core.grasp import Grasp
    from graspbag.core.transforms import STANDARD_CROP_PX

    rng = np.random.default_rng(seed)
    config = BeliefMapConfig(map_px=map_px, crop_px=max(STANDARD_CROP_PX, map_px))
    maps = np.empty((batch, hypotheses, map_px, map_px), dtype=np.float32)
    for b in range(batch):
        for m in range(hypotheses):
            g = Grasp(
                x_px=rng.uniform(0.3, 0.7) * map_px,
                y_px=rng.uniform(0.3, 0.7) * map_px,
                theta_rad=rng.uniform(-np.pi / 2, np.pi / 2),
                h_px=rng.uniform(0.05, 0.12) * map_px,
                w_px=rng.uniform(0.08, 0.25) * map_px,
            )
            maps[b, m] = render_map_grasp(g, config) * rng.uniform(0.5, 1.0)
    maps += rng.normal(0.0, noise, size=maps.shape).astype(np.float32)
    return maps


def bench_ranking(
    hypotheses: Sequence[int] = (1, 5, 10, 20, 40),
    batch_size: int = 8,
    map_px: int = 128,
    repeats: int = 20,
    warmup: int = 3,
    device: str = "cpu",
    noise: float = 0.01,
) -> RankingBench:
    """Time :func:`graspbag.core.ranking.rank_maps` per frame (median over repeats, warm-up excluded),
    and each ranking score alone on its fits (20 and 40 hypotheses: M = 5 at 4 and 8 test-time
    transforms ranked together; the learned score with a regression of unit weights: its cost does not
    depend on their values)."""
    import torch

    from graspbag.core.learned import FEATURES, LearnedRanker
    from graspbag.core.ranking import RankingConfig, Score, rank_maps, score_values

    n = len(FEATURES)
    config = RankingConfig(learned=LearnedRanker((0.0,) * n, (1.0,) * n, (1.0,) * n, 0.0))
    per_frame: dict[int, float] = {}
    iterations: dict[int, int] = {}
    scores: dict[str, dict[int, float]] = {s.value: {} for s in Score}
    for m in hypotheses:
        maps = torch.from_numpy(synthetic_predictions(batch_size, m, map_px, seed=m, noise=noise)).to(device)

        def run(maps: torch.Tensor = maps) -> object:
            result = rank_maps(maps, config)
            if maps.is_cuda:
                torch.cuda.synchronize()
            return result

        per_frame[m] = median_ms(run, repeats, warmup) / batch_size
        fits = rank_maps(maps, config)
        iterations[m] = fits.iterations
        for s in Score:
            timed = functools.partial(score_values, s, fits, config)
            scores[s.value][m] = median_ms(timed, repeats, warmup) / batch_size
    return RankingBench(
        per_frame, iterations, scores, batch_size, map_px, torch.get_num_threads(), device, noise
    )


@dataclass(frozen=True, slots=True)
class ModelRankingBench:
    """Per-frame ranking time of a model's own maps, by test-time views a frame."""

    model: str
    scene: str
    heads: int
    map_px: int
    batch_size: int
    ms_per_frame: dict[int, float]  #: views → the ranking of the frame's M x views maps
    with_views_ms_per_frame: dict[int, float]  #: views → the views mapped back, then ranked
    iterations: dict[int, int]
    refit_no_grasp: bool
    threads: int

    def headline(self) -> str:
        refit = ", a frame with no grasp refitted" if self.refit_no_grasp else ""
        return (
            f"GMM ranking of {self.model}'s maps (M = {self.heads}, {self.map_px}x{self.map_px}) of "
            f"{self.batch_size} generated {self.scene} frames ranked together, its own ranking{refit}"
        )

    def lines(self) -> list[str]:
        return [
            f"  x{n} ({self.heads * n:2d} hypotheses): {ms:7.3f} ms/frame; with the views mapped back: "
            f"{self.with_views_ms_per_frame[n]:7.3f}  ({self.iterations[n]} EM iterations at most)"
            for n, ms in self.ms_per_frame.items()
        ]

    def as_dict(self) -> dict[str, object]:
        return {
            "bench": "ranking",
            "model": self.model,
            "scene": self.scene,
            "heads": self.heads,
            "map_px": self.map_px,
            "batch_size": self.batch_size,
            "ms_per_frame": {str(v): round(t, 4) for v, t in self.ms_per_frame.items()},
            "with_views_ms_per_frame": {str(v): round(t, 4) for v, t in self.with_views_ms_per_frame.items()},
            "em_iterations": {str(v): n for v, n in self.iterations.items()},
            "refit_no_grasp": self.refit_no_grasp,
            "threads": self.threads,
            "machine": machine(),
        }


def bench_model_ranking(
    model: Path,
    scene: str = "textured",
    views: Sequence[int] = (1, 4, 8),
    batch_size: int = 8,
    repeats: int = 20,
    warmup: int = 3,
    seed: int = 0,
) -> ModelRankingBench:
    """Time the ranking as ``graspbag run`` ranks a batch (the model's own ranking: its score, gate
    and refit) on the maps the model makes of ``batch_size`` generated frames of ``scene``, at each
    count of test-time ``views``: the ranking alone, and with the views' maps mapped back into the
    plain crop first (what the run's ranking stage does besides making the hypotheses), timed in turns.
    The network runs fused in fp32 once per count, untimed."""
    import torch

    from graspbag.core.ranking import RankingConfig
    from graspbag.errors import ConfigError
    from graspbag.model.checkpoint import is_quality_map_model, load_model
    from graspbag.model.config import Precision
    from graspbag.model.inference import Engine, Predictor, tta_views, view_pixels

    ckpt = load_model(model)
    if is_quality_map_model(ckpt):
        raise ConfigError(
            f"{model}: bench ranking --model times graspbag's GMM ranking; an ONNX "
            "quality-map detector decodes its maps without it (bench pipeline times it)"
        )
    ranking, pre = ckpt.ranking(RankingConfig()), ckpt.preprocess()
    network = ckpt.build_for(Precision.FP32, Engine.FUSED.value)
    predictor = Predictor(network, torch.device("cpu"), Precision.FP32, ranking, engine=Engine.FUSED)
    images = [np.ascontiguousarray(bgr[:, :, ::-1]) for bgr in scene_frames(batch_size, seed, scene)]
    alone: dict[int, float] = {}
    mapped: dict[int, float] = {}
    iterations: dict[int, int] = {}
    for n in views:
        each = [tta_views(pre, im.shape[1], im.shape[0], n) for im in images]
        pixels = np.concatenate(
            [view_pixels(im, v, pre.input_px) for im, v in zip(images, each, strict=True)]
        )
        with torch.no_grad():
            maps = predictor.maps(torch.from_numpy(pixels)).float().cpu().numpy()
        maps = np.ascontiguousarray(maps.reshape(len(images), n, *maps.shape[1:]))
        side = maps.shape[-1]
        pooled = predictor.pool_batch(maps, each, side)
        timed = interleaved_median_ms(
            {
                "alone": functools.partial(predictor.rank, pooled),
                "mapped": functools.partial(_views_ranked, predictor, maps, each, side),
            },
            repeats,
            warmup,
        )
        alone[n], mapped[n] = timed["alone"] / len(images), timed["mapped"] / len(images)
        iterations[n] = predictor.rank(pooled).iterations
    return ModelRankingBench(
        Path(model).name, scene, int(maps.shape[2]), int(maps.shape[-1]), len(images), alone, mapped,
        iterations, ranking.refit_no_grasp, torch.get_num_threads(),
    )  # fmt: skip


def _views_ranked(predictor: Any, maps: np.ndarray, views: list[Any], side: int) -> object:
    """What the run's ranking stage does with a batch's maps before the hypotheses: views, ranking."""
    return predictor.rank(predictor.pool_batch(maps, views, side))
