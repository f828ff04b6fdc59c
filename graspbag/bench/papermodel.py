"""``graspbag bench paper-model``: the paper-size model (ResNet-50, M = 10, 256 px) trained a few
minutes on synthetic data and cached, for the benches that time a trained network."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

PAPER_MODEL_STEPS = 740  #: training steps of the cached paper-size model (batch 5)


def paper_model_path() -> Path:
    """Where ``graspbag bench paper-model`` caches its checkpoint: ``$GRASPBAG_CACHE_DIR`` or
    ``~/.cache/graspbag``."""
    root = os.environ.get("GRASPBAG_CACHE_DIR") or Path.home() / ".cache" / "graspbag"
    return Path(root) / "paper-synth-m10.pt"


def make_paper_model(
    output: str | Path | None = None,
    steps: int = PAPER_MODEL_STEPS,
    device: str = "auto",
    callback: Any = None,
) -> Path:
    """The paper's network (ResNet-50 FCRN, M = 10, 256 px), trained ``steps`` steps on a small
    synthetic set and exported in fp16: not a grasp detector, but maps shaped like a trained model's
    (blobs, not noise), so that the ranking costs in ``bench pipeline --paper-model`` are a real run's."""
    import tempfile

    from graspbag.datasets.preprocess import AugmentConfig
    from graspbag.datasets.synth import SynthConfig, generate
    from graspbag.model.checkpoint import export_checkpoint
    from graspbag.model.config import ModelConfig, TrainConfig
    from graspbag.model.inference import resolve_device
    from graspbag.model.precision import default_precision
    from graspbag.model.training import train

    output = Path(output) if output else paper_model_path()
    precision = default_precision(resolve_device(device))
    with tempfile.TemporaryDirectory(prefix="graspbag-paper-") as tmp:
        data = Path(tmp) / "synth"
        generate(data, SynthConfig(objects_per_class=3, views=4, seed=2))
        config = TrainConfig(
            fold=-1,
            epochs=steps,  # an upper bound: max_steps ends the training
            batch_size=5,
            optimizer="adam",
            lr=1e-3,
            weight_decay=1e-4,
            sigma_across_px=2.0,
            augment=AugmentConfig(copies=2),
            precision=precision,
            device=device,
            max_steps=steps,
        )
        trained = train(data, Path(tmp) / "paper.pt", ModelConfig(hypotheses=10), config, callback=callback)
        output.parent.mkdir(parents=True, exist_ok=True)
        label = f"paper-size FCRN trained {steps} steps on synthetic data: for timing only"
        return export_checkpoint(trained, output, half=True, label=label)
