"""A network run by another runtime than torch (OpenVINO, onnxruntime): what the predictor calls, and
where those runtimes keep what they convert."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from graspbag.model.config import Precision


class PeerNetwork:
    """``(B, 3, S, S)`` uint8 pixels in, ``(B, M, S/2, S/2)`` float32 maps out (torch tensors, on the
    CPU); :attr:`engine` names the runtime (an :class:`~graspbag.model.inference.Engine` value)."""

    engine = ""

    def __init__(self, precision: Precision | str) -> None:
        self.precision = Precision(precision)

    def check(self, device: torch.device) -> None:
        """A usage error (:class:`~graspbag.model.config.PrecisionUnavailable`) when this runtime cannot
        run the network at :attr:`precision` on ``device``."""
        raise NotImplementedError

    def __call__(self, pixels: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError


def cache_root() -> Path:
    """``$GRASPBAG_CACHE_DIR`` (else ``~/.cache/graspbag``): converted networks, compiled ones, the
    paper model of the benches."""
    return Path(os.environ.get("GRASPBAG_CACHE_DIR") or Path.home() / ".cache" / "graspbag")


def write_entry(path: Path, data: bytes) -> None:
    """A cache file written whole or not at all (a temporary file renamed); an unwritable cache costs
    the next run a conversion, nothing else."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except OSError:
        tmp.unlink(missing_ok=True)
