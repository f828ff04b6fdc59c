"""``graspbag bench precision``: the reduced precisions against fp32 in quality (top-1 agreement and
accuracy), on images and on generated frames."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from graspbag.bench.common import (
    machine,
    resolve_precision,
    skipped,
    synthetic_recording,
)
from graspbag.core.metric import top1_agreement


def bench_precision(
    model: str | Path | None = None,
    data: str | Path | None = None,
    recording: str | Path | None = None,
    precision: str = "auto",
    device: str = "auto",
    batch_size: int = 8,
    synthetic_frames: int = 160,
) -> dict[str, Any]:
    """Reduced precision against fp32: top-1 agreement on recordings and on an evaluation set, and the
    evaluation accuracy in both (default data: a fresh synthetic set, the shipped fixture and, with
    ``synthetic_frames``, a generated 640x480 JPEG recording of that many frames). ``auto``: fp16 on
    CUDA, bf16 on the CPU; a precision the device lacks is :func:`skipped`, not compared."""
    import tempfile

    from graspbag.core.ranking import RankingConfig
    from graspbag.datasets.cornell import read_cornell
    from graspbag.datasets.fixtures import shipped_fixture
    from graspbag.datasets.synth import SynthConfig, generate
    from graspbag.model.checkpoint import load_checkpoint
    from graspbag.model.config import Precision
    from graspbag.model.inference import Predictor, resolve_device
    from graspbag.model.shipped import demo_checkpoint
    from graspbag.review.evaluation import evaluate_model, summarise
    from graspbag.run.config import RunConfig
    from graspbag.run.pipeline import run

    dev = resolve_device(device)
    precision, lacking = resolve_precision(dev, precision, reduced=True)
    if lacking:
        return skipped("precision", dev, precision, lacking)
    ckpt_path = Path(model) if model else demo_checkpoint()
    ckpt = load_checkpoint(ckpt_path)
    pre = ckpt.preprocess()
    with tempfile.TemporaryDirectory(prefix="graspbag-precision-") as tmp:
        if data is None:
            data = generate(Path(tmp) / "synth", SynthConfig(objects_per_class=2, views=3, seed=77)).root
        samples = read_cornell(data).samples
        results = {}
        for prec in ("fp32", precision):
            # ranked as evaluate and run rank it: with the model's own template sigma and too-wide gate
            predictor = Predictor(ckpt.build_for(prec), dev, prec, ckpt.ranking(RankingConfig()))
            results[prec] = evaluate_model(predictor, samples, pre, batch_size)
        tops = {k: [r.hypotheses[0].grasp for r in v] for k, v in results.items()}
        acc = {k: summarise(0, v).top1 for k, v in results.items()}
        rec = Path(recording) if recording else shipped_fixture()

        def both(path: Path) -> dict[str, list[Any]]:
            tops = {}
            for prec in ("fp32", precision):
                out = Path(tmp) / f"{prec}.mcap"
                run(
                    RunConfig(
                        path,
                        out,
                        checkpoint=ckpt_path,
                        batch_size=batch_size,
                        device=device,
                        precision=Precision(prec),
                        force=True,
                    )
                )
                tops[prec] = _top_grasps(out)
            return tops

        frames = both(rec)
        generated = (
            both(synthetic_recording(Path(tmp) / "generated.mcap", synthetic_frames, seed=5))
            if synthetic_frames
            else {"fp32": [], precision: []}
        )
    return {
        "bench": "precision",
        "model": str(ckpt_path),
        "device": str(dev),
        "precision": precision,
        "measured": ["fp32", precision],
        "skipped": {},
        "machine": machine(dev),
        "eval_images": len(samples),
        "eval_agreement": round(top1_agreement(tops["fp32"], tops[precision]), 4),
        "eval_top1_fp32": round(acc["fp32"], 4),
        f"eval_top1_{precision}": round(acc[precision], 4),
        "eval_top1_delta_points": round(100 * (acc[precision] - acc["fp32"]), 2),
        "recording": str(rec),
        "recording_frames": len(frames["fp32"]),
        "recording_agreement": round(top1_agreement(frames["fp32"], frames[precision]), 4),
        "generated_recording_frames": len(generated["fp32"]),
        "generated_recording_agreement": round(top1_agreement(generated["fp32"], generated[precision]), 4)
        if synthetic_frames
        else None,
    }


def _top_grasps(path: Path) -> list[Any]:
    """The top-1 grasp of every frame of a graspbag output, in file order."""
    from graspbag.core.grasp import Grasp
    from graspbag.io.outputs import HYPOTHESES, records

    out = []
    for _, _, r in records(path, HYPOTHESES):
        top = r["hypotheses"][0] if r["hypotheses"] else None
        g = top["grasp"] if top and top["valid"] else None
        out.append(None if g is None else Grasp(g["x_px"], g["y_px"], g["theta_rad"], g["h_px"], g["w_px"]))
    return out
