"""Recordings for the docs scripts: ``N`` camera frames (foxglove.CompressedImage, JPEG or PNG) of a
seeded noise picture with a red box, written with graspbag's own MCAP writer.

Usage: python3 docs/make_recording.py OUT.mcap --frames N [--size W H] [--format jpeg|png] [--same]
(``--same``: one picture for every frame, encoded once — for frames of many megapixels).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

from graspbag.io.annotate import compressed_image
from graspbag.io.mcapwriter import McapOutput

T0, PERIOD = 1_700_000_000 * 10**9, 50_000_000


def picture(i: int, size: tuple[int, int]) -> np.ndarray:
    """Frame ``i``: 64x48 seeded noise with a red box, scaled to ``size`` (nearest pixel)."""
    rgb = (np.random.default_rng(i).random((48, 64, 3)) * 255).astype(np.uint8)
    cv2.rectangle(rgb, (10 + i % 20, 10), (40, 30), (200, 40, 40), -1)
    if size == (64, 48):
        return rgb
    return cv2.resize(rgb, size, interpolation=cv2.INTER_NEAREST)


def write(out: Path, frames: int, size: tuple[int, int], fmt: str, same: bool) -> Path:
    def encoded(i: int) -> bytes:
        return bytes(cv2.imencode(f".{fmt}", picture(i, size)[:, :, ::-1])[1].tobytes())

    once = encoded(0) if same else b""
    with McapOutput(out, force=True) as mcap:
        channel = mcap.protobuf_channel("/cam", CompressedImage)
        for i in range(frames):
            t = T0 + i * PERIOD
            mcap.write_proto(channel, t, compressed_image(once or encoded(i), fmt, t, "cam"))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--frames", type=int, required=True)
    parser.add_argument("--size", type=int, nargs=2, default=(320, 240), metavar=("W", "H"))
    parser.add_argument("--format", choices=("jpeg", "png"), default="jpeg")
    parser.add_argument("--same", action="store_true")
    a = parser.parse_args()
    write(a.out, a.frames, (a.size[0], a.size[1]), a.format, a.same)


if __name__ == "__main__":
    main()
