"""A checkpoint's network as ONNX, for deployment outside graspbag (``graspbag export CKPT --onnx``).

The graph takes ``pixels``, uint8 RGB ``(N, 3, S, S)`` — the image's standard crop (or ROI) resized to
the network input, as graspbag's preprocessing makes it — with the network's own normalisation
inside, and gives ``maps``, float32 ``(N, M, S/2, S/2)`` belief maps; the batch is dynamic. The
up-projections are exported in their pixel-shuffle form (:func:`graspbag.model.deployform.deploy_form`,
the same map to float rounding): the fast form's strided interleave is exported wrongly by torch's
TorchScript-based exporter (0.52 off on maps that peak at 0.53, measured on the demo model). The
model's config, the checkpoint's sha256, the preprocessing and the inference it was measured with
are in the ONNX metadata; the export is checked against torch's own output before it is written.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from graspbag import __version__
from graspbag.errors import CheckpointError, ConfigError
from graspbag.io.files import write_atomic
from graspbag.model.deployform import MapsOnly, onnx_bytes

TOLERANCE = 1e-4  #: the largest difference to torch's maps an export may have


def require_onnx() -> None:
    """A usage error (before any model loads) when the ``onnx`` extra is not installed."""
    try:
        import onnx  # noqa: F401
    except ImportError as err:
        raise ConfigError(
            "--onnx needs the onnx package: pip install 'graspbag[onnx]' (onnx, and onnxruntime to check "
            "the export)"
        ) from err


def metadata(ckpt: Any) -> dict[str, str]:
    """What the ONNX file says about itself (``metadata_props``; values are strings)."""
    pre = ckpt.preprocess()
    return {
        "graspbag_version": __version__,
        "checkpoint_sha256": ckpt.sha256,
        "model_config": json.dumps(ckpt.config.as_dict(), sort_keys=True),
        "preprocess": json.dumps(
            {
                "input": "pixels: uint8 RGB (N, 3, input_px, input_px): the centred square crop of "
                "crop_px_at_480_rows pixels of a 480-row image (scaled with the height), resized",
                "crop_px_at_480_rows": pre.crop_px,
                "input_px": pre.input_px,
                "map_px": ckpt.config.map_px,
            },
            sort_keys=True,
        ),
        "output": "maps: float32 (N, M, map_px, map_px) belief maps, one per hypothesis head",
        "inference": json.dumps({"tta": ckpt.trained_with.tta}),
        "label": str(ckpt.provenance.get("label", "")),
    }


def export_onnx(src: str | Path, dst: str | Path) -> tuple[Path, float]:
    """Write ``src``'s network as ONNX at ``dst``; returns the path and the largest difference to torch's
    maps on a random batch (checked with onnxruntime when it is installed; else NaN)."""
    import onnx

    from graspbag.model.checkpoint import load_checkpoint

    ckpt = load_checkpoint(src)
    graph = onnx.load_from_string(onnx_bytes(ckpt.build().eval(), ckpt.config.input_px))
    for key, value in metadata(ckpt).items():
        entry = graph.metadata_props.add()
        entry.key, entry.value = key, value
    graph.doc_string = f"graspbag {__version__}: {ckpt.provenance.get('label', 'a grasp detector')}"
    data = graph.SerializeToString()
    worst = _check(data, MapsOnly(ckpt.build().eval()).eval(), ckpt.config.input_px)
    if worst > TOLERANCE:
        raise CheckpointError(
            f"{src}: the ONNX export's maps differ from torch's by {worst:.3g} (more than {TOLERANCE}); "
            "not written"
        )
    return write_atomic(dst, data, "ONNX model"), worst


def _check(data: bytes, net: torch.nn.Module, side: int) -> float:
    """The largest difference between onnxruntime's maps and torch's on another batch size."""
    try:
        import onnxruntime as ort
    except ImportError:
        return float("nan")
    session = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    pixels = torch.randint(
        0, 256, (3, 3, side, side), dtype=torch.uint8, generator=torch.Generator().manual_seed(1)
    )
    got = session.run(["maps"], {"pixels": pixels.numpy()})[0]
    with torch.no_grad():
        want = net(pixels).numpy()
    return float(np.abs(got - want).max())
