"""The paper's evaluation: top-1, lower-limit and upper-limit accuracy per split and fold.

- **top-1** (Table 1): the top-ranked hypothesis of each image is correct by the rectangle metric;
- **lower limit** (Table 2): every hypothesis counted on its own (the fraction of all hypotheses that
  are correct);
- **upper limit** (Table 2): an image counts when any of its hypotheses is correct.

A hypothesis that decoded to "no grasp" counts as wrong. Top-1 is also reported under every ranking
score (GMM NLL and peak amplitude) from the same predictions, so the rankings compare on equal terms.
``oracle`` evaluates decode(encode(ground truth)) instead of a model: the accuracy ceiling of the
representation.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from numpy.typing import NDArray

from graspbag.core.beliefmaps import BeliefMapConfig, render_map_grasp
from graspbag.core.grasp import Grasp
from graspbag.core.metric import MetricConfig, is_correct
from graspbag.core.ranking import (
    NoGrasp,
    RankingConfig,
    RankingResult,
    Score,
    learned_features,
    rank_maps,
    score_values,
)
from graspbag.datasets.cornell import GraspSample
from graspbag.datasets.preprocess import PreprocessConfig
from graspbag.datasets.splits import SplitKind
from graspbag.io.files import write_atomic
from graspbag.model.checkpoint import Checkpoint, is_quality_map_model
from graspbag.model.config import ALL_TRAIN, ESTIMATE, Precision
from graspbag.model.inference import Predictor, Prepared, default_batch_size, prepare, with_depth
from graspbag.review.evaloutputs import save_figures, write_eval_mcap
from graspbag.review.results import ImageResult


@dataclass(frozen=True, slots=True)
class FoldResult:
    fold: int
    images: int
    top1: float
    lower: float
    upper: float
    top1_by_score: dict[str, float]
    no_grasp_rate: float  #: fraction of hypotheses that decoded to "no grasp"

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True, slots=True)
class EvalReport:
    split: str
    mode: str  #: "model" or "oracle"
    folds: list[FoldResult]
    score: str
    models: list[str] = field(default_factory=list)
    roundtrip: dict[str, float] | None = None  #: oracle mode: decoded against annotated rectangles

    @property
    def mean(self) -> dict[str, Any]:
        def avg(key: str) -> float:
            return float(np.mean([getattr(f, key) for f in self.folds]))

        scores = self.folds[0].top1_by_score.keys() if self.folds else []
        return {
            "top1": avg("top1"),
            "lower": avg("lower"),
            "upper": avg("upper"),
            "images": int(sum(f.images for f in self.folds)),
            "top1_by_score": {
                s: float(np.mean([f.top1_by_score.get(s, math.nan) for f in self.folds])) for s in scores
            },
            "no_grasp_rate": avg("no_grasp_rate"),
        }

    def as_dict(self) -> dict[str, Any]:
        return {
            "split": self.split,
            "mode": self.mode,
            "score": self.score,
            "models": self.models,
            "folds": [f.as_dict() for f in self.folds],
            "mean": self.mean,
            **({"oracle_roundtrip": self.roundtrip} if self.roundtrip else {}),
        }

    def markdown(self) -> str:
        scores = list(self.folds[0].top1_by_score) if self.folds else []
        head = (
            "| fold | images | top-1 | lower | upper | " + " | ".join(f"top-1 ({s})" for s in scores) + " |"
        )
        rule = "|" + "---|" * (5 + len(scores))
        rows = [head, rule]

        def pct(v: float) -> str:
            return f"{100 * v:.1f}"

        for f in self.folds:
            rows.append(
                f"| {'estimate' if f.fold == ESTIMATE else f.fold} | {f.images} | {pct(f.top1)} | {pct(f.lower)} | {pct(f.upper)} | "
                + " | ".join(pct(f.top1_by_score.get(s, math.nan)) for s in scores)
                + " |"
            )
        m = self.mean
        rows.append(
            f"| mean | {m['images']} | {pct(m['top1'])} | {pct(m['lower'])} | {pct(m['upper'])} | "
            + " | ".join(pct(m["top1_by_score"][s]) for s in scores)
            + " |"
        )
        return "\n".join(rows)


def top_by_score(
    result: RankingResult, score: Score, ranking: RankingConfig = RankingConfig()
) -> NDArray[np.int64]:
    """(B,) the top hypothesis under a score, from one set of fits (invalid ones never win)."""
    key = score_values(score, result, ranking)
    top: NDArray[np.int64] = np.argmin(key, axis=1)
    return top


def _image_results(
    chunk: Sequence[GraspSample],
    prepared: Sequence[Prepared],
    maps: torch.Tensor,
    result: RankingResult,
    metric: MetricConfig,
    keep_maps: bool,
    ranking: RankingConfig,
    with_features: bool = False,
    one_heatmap: bool = False,
) -> list[ImageResult]:
    out = []
    scores = [s for s in Score if s is not Score.LEARNED or ranking.learned is not None]
    if one_heatmap:  # a quality-map model: its peaks' quality is its only score
        scores = [Score.PEAK]
    tops = {s.value: top_by_score(result, s, ranking) for s in scores}
    feats = learned_features(result) if with_features else None  # for learning the learned score
    for b, (sample, prep) in enumerate(zip(chunk, prepared, strict=True)):
        hyps = result.hypotheses(b, prep.to_map.inverse())
        truths = list(sample.positives)
        correct = [is_correct(h.grasp, truths, metric) for h in hyps]
        by_index = {h.index: c for h, c in zip(hyps, correct, strict=True)}
        top1 = {s: bool(result.valid[b, tops[s][b]]) and by_index[int(tops[s][b])] for s in tops}
        right = np.array([by_index[i] for i in range(len(hyps))], dtype=bool)
        kept = (maps[b, :1] if one_heatmap else maps[b]).float().cpu().numpy() if keep_maps else None
        f = feats[b] if feats is not None else None
        out.append(ImageResult(sample, hyps, correct, top1, kept, f, result.valid[b], right))
    return out


def evaluate_model(
    predictor: Predictor,
    samples: Sequence[GraspSample],
    pre: PreprocessConfig,
    batch_size: int = 8,
    metric: MetricConfig = MetricConfig(),
    keep_maps: int = 0,
    progress: Callable[[int], None] | None = None,
    tta: int = 1,
    tta_pool: bool = False,
    with_features: bool = False,
) -> list[ImageResult]:
    """Predict, rank and score every sample (the centre crop; with ``tta`` > 1, the maps averaged over
    that many test-time transforms, :meth:`Predictor.predict_augmented`); ``with_features``: each
    result also carries the learned score's features (what learning it needs)."""
    out: list[ImageResult] = []
    for i in range(0, len(samples), batch_size):
        chunk = list(samples[i : i + batch_size])
        if tta > 1:
            images = [s.read_image() for s in chunk]
            depths = [s.read_depth() for s in chunk] if predictor.sees_depth else None
            prepared, maps, result = predictor.predict_augmented(images, pre, tta, tta_pool, depths)
        else:
            prepared = [_prepared(s, pre, predictor.sees_depth) for s in chunk]
            maps, result = predictor.predict(prepared)
        keep = keep_maps > len(out)
        out += _image_results(
            chunk,
            prepared,
            maps,
            result,
            metric,
            keep,
            predictor.ranking,
            with_features,
            predictor.one_heatmap,
        )
        if progress:
            progress(len(chunk))
    return out


def _prepared(sample: GraspSample, pre: PreprocessConfig, depth: bool) -> Prepared:
    """The plain crop of a sample; for a model that sees depth, with its depth first, as a run makes it."""
    image = sample.read_image()
    p = prepare(image, pre)
    if not depth:
        return p
    pixels = with_depth(
        sample.read_depth(),
        image.shape[:2],
        p.pixels[None],
        [pre.to_input(image.shape[1], image.shape[0])],
        pre.input_px,
    )
    return Prepared(pixels[0], p.to_map)


def evaluate_oracle(
    samples: Sequence[GraspSample],
    pre: PreprocessConfig,
    maps_config: BeliefMapConfig,
    ranking: RankingConfig = RankingConfig(),
    metric: MetricConfig = MetricConfig(),
    keep_maps: int = 0,
    progress: Callable[[int], None] | None = None,
) -> list[ImageResult]:
    """decode(encode(ground truth)): each positive as one hypothesis, through the standard crop."""
    out: list[ImageResult] = []
    for sample in samples:
        h, w = sample.read_image().shape[:2]
        to_map = pre.to_map(w, h)
        maps = np.stack(
            [
                render_map_grasp(to_map.apply_grasp(Grasp.from_corners(c)), maps_config)
                for c in sample.positives
            ]
        )
        tensor = torch.from_numpy(maps)[None]
        result = rank_maps(tensor, ranking)
        prep = Prepared(np.zeros((3, 1, 1), np.uint8), to_map)
        out += _image_results([sample], [prep], tensor, result, metric, keep_maps > len(out), ranking)
        if progress:
            progress(1)
    return out


def oracle_roundtrip(results: Sequence[ImageResult]) -> dict[str, float]:
    """How close decode(encode(r)) comes to each annotated rectangle r (oracle results: hypothesis k is
    positive k): IoU against the annotated quadrilateral and angle error."""
    from graspbag.core.grasp import angle_difference
    from graspbag.core.metric import polygon_iou

    ious, angles, lost = [], [], 0
    for r in results:
        for h in r.hypotheses:
            truth = r.sample.positives[h.index]
            if h.grasp is None:
                lost += 1
                continue
            ious.append(polygon_iou(truth, h.grasp.corners()))
            angles.append(
                math.degrees(angle_difference(h.grasp.theta_rad, Grasp.from_corners(truth).theta_rad))
            )
    iou = np.array(ious) if ious else np.array([math.nan])
    ang = np.array(angles) if angles else np.array([math.nan])
    return {
        "rectangles": float(len(ious) + lost),
        "no_grasp": float(lost),
        "iou_median": round(float(np.median(iou)), 4),
        "iou_p1": round(float(np.percentile(iou, 1)), 4),
        "iou_min": round(float(iou.min()), 4),
        "share_iou_0.8_angle_5deg": round(float(np.mean((iou >= 0.8) & (ang <= 5))), 4),
        "angle_error_max_deg": round(float(ang.max()), 3),
    }


def summarise(fold: int, results: Sequence[ImageResult]) -> FoldResult:
    if not results:
        return FoldResult(fold, 0, math.nan, math.nan, math.nan, {s.value: math.nan for s in Score}, math.nan)
    n = len(results)
    all_correct = [c for r in results for c in r.correct]
    no_grasp = [h.reason is not NoGrasp.VALID for r in results for h in r.hypotheses]
    return FoldResult(
        fold=fold,
        images=n,
        top1=sum(r.correct[0] and r.hypotheses[0].valid for r in results) / n,
        lower=float(np.mean(all_correct)),
        upper=sum(any(r.correct) for r in results) / n,
        top1_by_score={s: sum(r.top1_by_score[s] for r in results) / n for s in results[0].top1_by_score},
        no_grasp_rate=float(np.mean(no_grasp)),
    )


def write_json(report: EvalReport, path: str | Path) -> None:
    write_atomic(path, json.dumps(report.as_dict(), indent=2, allow_nan=True) + "\n", "report")


@dataclass(frozen=True, slots=True)
class EvalRequest:
    """What ``graspbag evaluate`` was asked: the data, the models (none: the demo; or the oracle), the
    split and folds, and the outputs besides the report."""

    data: Path
    models: tuple[Path, ...] = ()
    oracle: bool = False
    split: str | None = None  #: None: the model's own split (image-wise for the oracle)
    fold: str | int | None = None  #: None: the model's own fold; "all": every fold; "estimate": see holdout
    holdout: int | None = None  #: nested CV: the held-out half (None: the model's own, if it has one)
    whole: bool = False  #: every image is a test image (data the model never saw)
    every_fold: bool = False  #: the one model for every fold's test images (it was trained on none of them)
    score: str = "template"
    refit_no_grasp: bool | None = None  #: :attr:`RankingConfig.refit_no_grasp` (None: the model's)
    batch_size: int | None = None  #: frames a pass (None: the device's default at the views a frame)
    device: str = "auto"
    precision: str = "fp32"
    engine: str = "fused"  #: :class:`~graspbag.model.inference.Engine`
    max_opening_px: float | None = None
    tta: int | None = None  #: test-time transforms (1: the single pass); None: the model's own inference
    tta_pool: bool = True  #: rank the transforms' M x tta hypotheses together (else average the maps)
    hypotheses: int | None = None  #: a quality-map model's peaks per image (None: its own)
    figures: Path | None = None
    figures_count: int = 12
    mcap_path: Path | None = None
    force: bool = False


def run_evaluation(
    request: EvalRequest, progress: Callable[[int], None] | None = None
) -> tuple[EvalReport, list[str]]:
    """The whole ``graspbag evaluate``: which folds, which model for each, then the report."""
    from graspbag.datasets.cornell_mcap import load_dataset
    from graspbag.errors import ConfigError, refuse_to_overwrite
    from graspbag.model.checkpoint import load_model
    from graspbag.model.shipped import DEMO_LABEL, demo_checkpoint

    r = request
    refuse_to_overwrite(r.mcap_path, r.force)
    notes: list[str] = []
    ckpts: list[tuple[Path, Checkpoint]] = []
    if r.every_fold and len(r.models) > 1:
        raise ConfigError("--every-fold evaluates one model on every fold: give one --model")
    if not r.oracle:
        paths = list(r.models) or [demo_checkpoint()]
        if not r.models:
            notes.append(f"model: the shipped demo checkpoint ({DEMO_LABEL})")
        ckpts = [(p, load_model(p)) for p in paths]
        if r.hypotheses is not None:
            if not all(is_quality_map_model(c) for _, c in ckpts):
                raise ConfigError("--hypotheses sets an ONNX quality-map model's peaks per image")
            ckpts = [(p, cast(Any, c).with_peaks(r.hypotheses)) for p, c in ckpts]
        foreign = [p.name for p, c in ckpts if is_quality_map_model(c) and "split" not in c.provenance]
        if foreign and r.split is None and r.fold is None and not r.whole:
            # a model trained elsewhere: no fold of this data is its test fold; every image is a test image
            r = replace(r, whole=True)
            notes.append(
                f"{', '.join(foreign)}: trained outside graspbag, so every image is a test image (--whole); "
                "weights trained on a random split of all of Cornell have seen most Cornell images"
            )
        if all(is_quality_map_model(c) for _, c in ckpts) and r.score == "template":
            r = replace(r, score="peak")  # what the default means for them: the peaks' quality
        notes += sorted({_inference_note(r, c) for _, c in ckpts})
    kind, folds, holdout = _folds(r, ckpts)
    dataset = load_dataset(r.data)
    fold_results, all_results, used = [], [], []
    for k in folds:
        chosen = None if r.oracle else _model_for_fold(r, ckpts, kind, k, holdout, len(folds), notes)
        if chosen is not None:
            used.append(str(chosen[0]))
        model = None if chosen is None else chosen[1]
        results = _evaluate_fold(r, dataset.samples, kind, k, holdout, model, progress)
        fold_results.append(summarise(k, results))
        all_results += results
        if r.figures:
            pre = PreprocessConfig() if chosen is None else chosen[1].preprocess()
            written = save_figures(results[: r.figures_count], r.figures / f"fold{k}", pre)
            notes.append(f"wrote {len(written)} figures to {r.figures / f'fold{k}'}")
    if r.mcap_path:
        write_eval_mcap(all_results, r.mcap_path, force=r.force)
        notes.append(f"wrote {r.mcap_path} ({len(all_results)} images)")
    roundtrip = oracle_roundtrip(all_results) if r.oracle else None
    if roundtrip:
        notes.append(_roundtrip_note(roundtrip))
    report = EvalReport(
        "none" if r.whole else kind.value if holdout is None else f"{kind.value}, half {holdout} held out",
        "oracle" if r.oracle else "model",
        fold_results,
        r.score,
        used,
        roundtrip,
    )
    return report, notes


def _folds(r: EvalRequest, ckpts: list[tuple[Path, Checkpoint]]) -> tuple[SplitKind, list[int], int | None]:
    """The split, the folds to evaluate and the held-out half (nested cross-validation): as asked,
    else the (first) model's own. A model trained on all of a half's complement (fold -1) is measured
    on the held-out half (ESTIMATE)."""
    from graspbag.datasets.splits import FOLDS, INNER_FOLDS
    from graspbag.errors import ConfigError

    own = {} if r.oracle or not ckpts else ckpts[0][1].provenance
    split = r.split or str(own.get("split", "image"))
    kind = SplitKind(split)
    holdout = r.holdout if r.holdout is not None else own.get("holdout")
    fold = r.fold
    if fold is None:
        fold = "all" if r.oracle or len(ckpts) > 1 else str(own.get("fold", 0))
    if holdout is not None and str(fold) == str(ALL_TRAIN):
        fold = "estimate"
    if r.whole:  # every image is a test image: the model's own fold (-1 for a final model) does not matter
        return kind, [0], None
    if r.fold is None and holdout is None and str(fold) == str(ALL_TRAIN):
        raise ConfigError(
            "the model was trained on every image of its data (fold -1), so none of it is held out: "
            "--whole measures it on every image here (on its own training images that is a check, not an "
            "estimate; a shipped model's held-out figures are in graspbag models)"
        )
    if holdout is None:
        if str(fold) == "estimate":
            raise ConfigError(
                "--fold estimate measures the held-out half of nested cross-validation: give --holdout"
            )
        n, what = FOLDS[kind], f"the {kind.value}-wise split"
    else:
        if kind is not SplitKind.OBJECT:
            raise ConfigError("--holdout: nested cross-validation is object-wise (--split object)")
        if str(fold) == "estimate":
            return kind, [ESTIMATE], int(holdout)
        n, what = INNER_FOLDS, f"nested cross-validation outside half {holdout}"
    if str(fold) != "all" and not (str(fold).isdigit() and int(fold) < n):
        raise ConfigError(f"--fold {fold!r}: {what} has folds 0..{n - 1} (or all)")
    return (
        kind,
        list(range(n)) if str(fold) == "all" else [int(fold)],
        None if holdout is None else int(holdout),
    )


def _model_for_fold(
    r: EvalRequest,
    ckpts: list[tuple[Path, Checkpoint]],
    kind: SplitKind,
    k: int,
    holdout: int | None,
    n_folds: int,
    notes: list[str],
) -> tuple[Path, Checkpoint]:
    """The checkpoint trained for fold ``k`` (by its provenance); with one model and one fold, that
    model with a note when it was trained for another."""
    from graspbag.errors import ConfigError

    if r.whole or r.every_fold:
        return ckpts[0]
    trained_for = ALL_TRAIN if k == ESTIMATE else k
    matching = [
        (p, c)
        for p, c in ckpts
        if c.provenance.get("split") == kind.value
        and int(c.provenance.get("fold", -1)) == trained_for
        and c.provenance.get("holdout") == holdout
    ]
    if not matching and len(ckpts) == 1 and n_folds == 1:
        path, ckpt = ckpts[0]
        own = ckpt.provenance
        notes.append(
            f"note: {path.name} was trained for {_trained_for(own.get('split'), own.get('fold'), own.get('holdout'))}, "
            f"not {_trained_for(kind.value, trained_for, holdout)}: its test images may be training images"
        )
        return ckpts[0]
    if not matching:
        raise ConfigError(
            f"no --model was trained for {_trained_for(kind.value, trained_for, holdout)}; "
            f"give one checkpoint per fold (their provenance names split, fold and held-out half)"
        )
    return matching[0]


def _trained_for(split: object, fold: object, holdout: object) -> str:
    """What a model was (or should have been) trained for, in words."""
    which = "" if holdout is None else f" outside held-out half {holdout}"
    return f"the {split}-wise split fold {'-1 (all of it)' if fold == ALL_TRAIN else fold}{which}"


def _evaluate_fold(
    r: EvalRequest,
    samples: tuple[GraspSample, ...],
    kind: SplitKind,
    k: int,
    holdout: int | None,
    ckpt: Checkpoint | None,
    progress: Callable[[int], None] | None,
) -> list[ImageResult]:
    """Fold ``k``'s test images through the model (or the oracle), ranked as the model was trained."""
    from graspbag.model.inference import resolve_device
    from graspbag.model.training import split_samples

    ranking = RankingConfig(score=Score(r.score), refit_no_grasp=r.refit_no_grasp)
    keep = r.figures_count if (r.figures or r.mcap_path) else 0
    if ckpt is None:
        pre, maps_config = PreprocessConfig(), BeliefMapConfig()
        test = list(samples) if r.whole else split_samples(samples, kind, k, 0, holdout).test
        oracle_ranking = replace(ranking, template_sigma_across_px=maps_config.sigma_across_px)
        return evaluate_oracle(test, pre, maps_config, oracle_ranking, keep_maps=keep, progress=progress)
    split_seed = int(ckpt.provenance.get("train_config", {}).get("split_seed", 0))
    test = list(samples) if r.whole else split_samples(samples, kind, k, split_seed, holdout).test
    device, engine, precision = resolve_device(r.device), r.engine, r.precision
    tta = ckpt.trained_with.tta if r.tta is None else r.tta
    batch = r.batch_size or default_batch_size(device, tta)
    if is_quality_map_model(ckpt):  # an ONNX of the GG-CNN convention: onnxruntime or OpenVINO, fp32
        device = torch.device("cpu") if r.device == "auto" else device
        from graspbag.model.autoengine import choose_engine

        model = cast(Any, ckpt)
        own = model.check_precision(None if precision in ("fp32", "auto") else Precision(precision))
        engine, precision = choose_engine(model, engine, device, batch * tta).engine, own.value
    elif engine == "auto":  # the fastest engine here at this precision (graspbag.model.autoengine)
        from graspbag.model.autoengine import choose

        choice = choose(ckpt, device, Precision(precision), batch * tta, ckpt.config.input_px)
        engine, precision = choice.engine, choice.precision
    predictor = Predictor(
        ckpt.build_for(precision, engine),
        device,
        precision,
        ckpt.ranking(ranking, r.max_opening_px),
        engine=engine,
    )
    return evaluate_model(
        predictor,
        test,
        ckpt.preprocess(),
        batch,
        keep_maps=keep,
        progress=progress,
        tta=tta,
        tta_pool=r.tta_pool,
    )


def _inference_note(r: EvalRequest, ckpt: Checkpoint) -> str:
    n = ckpt.trained_with.tta if r.tta is None else r.tta
    pooled = "M x N hypotheses ranked together" if r.tta_pool else "each head's maps averaged"
    if is_quality_map_model(ckpt):
        pooled = "the four maps averaged, then the peaks"
    how = "the single pass" if n == 1 else f"{n} test-time transforms, {pooled}"
    return f"inference: {how} ({'the model' if r.tta is None else '--tta'})"


def _roundtrip_note(roundtrip: dict[str, float]) -> str:
    return (
        f"oracle round trip of {int(roundtrip['rectangles'])} positives: IoU against the annotated rectangle "
        f"median {roundtrip['iou_median']:.3f}, 1st percentile {roundtrip['iou_p1']:.3f}, worst "
        f"{roundtrip['iou_min']:.3f}; worst angle error {roundtrip['angle_error_max_deg']:.2f} deg; "
        f"{100 * roundtrip['share_iou_0.8_angle_5deg']:.1f} % with IoU >= 0.8 and angle <= 5 deg"
    )


def int8_top1_on(
    ckpt: Checkpoint, model: Any, int8_ir: dict[str, bytes], data: str | Path, images: int
) -> dict[str, Any]:
    """Where the calibration images ``data`` are a labelled dataset (a Cornell directory or MCAP): top-1
    there at fp32 and at int8, with the model's own inference (what ``graspbag models`` shows), and with
    test-time views the two top-1 grasps' agreement too; else nothing. ``export --int8`` measures it
    (``functools.partial(int8_top1_on, data=..., images=...)``)."""
    from graspbag.core.metric import top1_agreement
    from graspbag.datasets.cornell_mcap import load_dataset
    from graspbag.errors import GraspbagError
    from graspbag.model import openvino_engine
    from graspbag.model.inference import Predictor

    try:
        samples = load_dataset(data).samples[:images]
    except (GraspbagError, OSError):
        return {}  # a recording, not a labelled dataset
    ranking, cpu, tta = ckpt.ranking(RankingConfig()), torch.device("cpu"), ckpt.trained_with.tta
    nets = {
        "fp32": Predictor(model, cpu, Precision.FP32, ranking),
        "int8": Predictor(
            openvino_engine.Network(openvino_engine.from_bytes(int8_ir), Precision.INT8),
            cpu,
            Precision.INT8,
            ranking,
        ),
    }
    results = {
        name: evaluate_model(p, samples, ckpt.preprocess(), tta=tta, tta_pool=True)
        for name, p in nets.items()
    }
    record: dict[str, Any] = {name: round(summarise(0, r).top1, 4) for name, r in results.items()}
    if tta > 1:  # how often a run with its inference gives fp32's answer (the agreement is single pass)
        tops = {n: [i.hypotheses[0].grasp if i.hypotheses else None for i in r] for n, r in results.items()}
        record["agreement"] = round(top1_agreement(tops["fp32"], tops["int8"]), 4)
    return {"top1_on_calibration": {**record, "images": len(samples), "tta": tta}}
