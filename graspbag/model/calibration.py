"""The images an int8 network is calibrated on: a Cornell directory or MCAP, or a camera recording (any
format graspbag reads), prepared exactly as training and runs prepare them."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch

from graspbag.datasets.preprocess import PreprocessConfig
from graspbag.errors import DatasetError
from graspbag.model.inference import prepare


def _spread(total: int, limit: int) -> set[int]:
    """Up to ``limit`` indices spread evenly over ``total`` items."""
    return set(np.linspace(0, total - 1, min(limit, total)).round().astype(int).tolist()) if total else set()


def _cornell_images(path: Path, limit: int) -> Iterator[np.ndarray]:
    from graspbag.datasets.cornell_mcap import load_dataset

    samples = load_dataset(path).samples
    for i in sorted(_spread(len(samples), limit)):
        yield samples[i].read_image()


def _recording_images(path: Path, limit: int) -> Iterator[np.ndarray]:
    """Frames spread over the recording's image topics, decoded one at a time (never all held)."""
    from graspbag.io.images import FrameError, is_image_type, to_frame
    from graspbag.io.recordings import open_recording

    with open_recording(path) as rec:
        stats = [s for s in rec.topics() if is_image_type(s.channel.msgtype)]
        wanted = _spread(sum(s.count for s in stats), limit)
        for i, m in enumerate(rec.messages(sorted({s.channel.topic for s in stats}))):
            if i in wanted:
                try:
                    yield to_frame(m, rec.deserialise(m)).rgb
                except FrameError:
                    continue  # an undecodable frame calibrates nothing


def _is_cornell(path: Path) -> bool:
    if path.is_dir():
        return any(path.rglob("pcd*r.png"))
    from graspbag.io.outputs import records

    try:
        return next(records(path, "graspbag.CornellLabel"), None) is not None
    except Exception:  # not an MCAP (a bag): a recording
        return False


def calibration_batches(
    data: str | Path, pre: PreprocessConfig, limit: int = 64, batch: int = 8
) -> Iterator[torch.Tensor]:
    """Up to ``limit`` images of ``data``, spread over it, as ``(B, 3, S, S)`` uint8 batches."""
    path = Path(data)
    if not path.exists():
        raise DatasetError(f"{path}: no such calibration data (a Cornell directory or MCAP, or a recording)")
    images = _cornell_images(path, limit) if _is_cornell(path) else _recording_images(path, limit)
    pixels: list[np.ndarray] = []
    for rgb in images:
        pixels.append(prepare(rgb, pre).pixels)
        if len(pixels) == batch:
            yield torch.from_numpy(np.stack(pixels))
            pixels = []
    if pixels:
        yield torch.from_numpy(np.stack(pixels))
