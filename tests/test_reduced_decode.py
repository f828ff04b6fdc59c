"""JPEG frames decoded at the reduced scale their network crop allows (libjpeg-turbo's DCT scaling): the
policy, the pixels' place in the image, the fallback for damaged data, and a run against
``--full-decode``."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import simplejpeg

from graspbag.core.transforms import Affine
from graspbag.datasets.preprocess import PreprocessConfig
from graspbag.io.images import ImageFields, decode_compressed_checked
from graspbag.model.inference import tta_views, view_pixels
from tests.helpers import graspbag_run

PRE = PreprocessConfig(crop_px=350, input_px=128, map_px=64)  #: the shipped models' crop and input


def _texture(width: int = 640, height: int = 480, seed: int = 0) -> np.ndarray:
    """A smooth random RGB texture: detail at every scale a decode could lose or shift."""
    noise = np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)
    return np.ascontiguousarray(cv2.GaussianBlur(noise, (0, 0), 2.0))


def _fixed(scale: int, width: int, height: int) -> int:
    return scale


def _jpeg(rgb: np.ndarray) -> bytes:
    return bytes(simplejpeg.encode_jpeg(rgb, 90, "RGB", "420"))


@pytest.mark.parametrize(
    ("size", "pre", "roi", "scale"),
    [
        ((640, 480), PRE, None, 2),  # the 350 px crop holds 2 x 128
        ((1280, 960), PRE, None, 4),
        ((2560, 1920), PRE, None, 8),
        ((641, 480), PRE, None, 1),  # 2 does not divide the width: the image's pixels would not line up
        ((640, 480), PreprocessConfig(crop_px=350, input_px=256, map_px=128), None, 1),  # the paper's input
        ((640, 480), PRE, (0, 0, 520), 4),
        ((640, 480), PRE, (0, 0, 200), 1),
        ((320, 240), PRE, None, 1),  # the crop is 175 px: under 2 x 128
    ],
)
def test_the_scale_keeps_the_crop_at_the_networks_input_size(
    size: tuple[int, int], pre: PreprocessConfig, roi: tuple[int, int, int] | None, scale: int
) -> None:
    assert pre.decode_scale(*size, roi=roi) == scale


def test_a_jpeg_is_decoded_at_the_scale_allowed_and_a_png_at_full_size() -> None:
    rgb = _texture()
    fields = ImageFields(0, "camera", True, _jpeg(rgb))
    for scale in (1, 2, 4, 8):
        got, warning, used = decode_compressed_checked(fields, functools.partial(_fixed, scale))
        assert used == scale and warning is None and got.shape == (480 // scale, 640 // scale, 3)
    full, _, _ = decode_compressed_checked(fields)
    half, _, _ = decode_compressed_checked(fields, lambda w, h: 2)
    # libjpeg's 1/2 decode is (close to) the mean of each 2x2 block of the full one
    blocks = full.reshape(240, 2, 320, 2, 3).mean(axis=(1, 3))
    assert np.abs(half - blocks).mean() < 2.0
    _ok, png = cv2.imencode(".png", rgb[:, :, ::-1])
    got, _, used = decode_compressed_checked(ImageFields(0, "camera", True, png.tobytes()), lambda w, h: 2)
    assert used == 1 and got.shape == (480, 640, 3)


def test_a_damaged_jpeg_is_decoded_at_full_size_with_what_was_recovered() -> None:
    """Damage the strict scaled decode refuses goes the full decode's way, which says what it
    recovered from (the run's warning; tests/test_hostile.py runs such a frame)."""
    from tests import hostile

    rgb = cv2.resize(hostile.picture(3), (320, 240), interpolation=cv2.INTER_NEAREST)
    data = bytearray(hostile.jpeg_bytes(rgb))
    data[len(data) // 2 : len(data) // 2 + 16] = bytes(16)
    damaged = ImageFields(0, "camera", True, bytes(data))
    got, warning, used = decode_compressed_checked(damaged, lambda w, h: 2)
    assert used == 1 and got.shape == (240, 320, 3) and warning is not None


def test_the_reduced_network_input_lines_up_with_the_full_one() -> None:
    """Pixel ``i`` of a 1/2 decode sits at ``2 i + 0.5`` of the image: the network input made through
    that mapping is closest to the full decode's, closer than a quarter of a reduced pixel either way."""
    data = _jpeg(_texture())
    full = simplejpeg.decode_jpeg(data, "RGB")
    half = simplejpeg.decode_jpeg(data, "RGB", min_width=320, min_height=240, min_factor=2)
    views = tta_views(PRE, 640, 480, 4)
    want = view_pixels(full, views, PRE.input_px).astype(np.float64)

    def difference(offset: float) -> float:
        got = view_pixels(half, views, PRE.input_px, Affine(2.0, 0.0, offset, 0.0, 2.0, offset))
        return float(np.abs(got - want).mean())

    assert Affine.reduced(2) == Affine(2.0, 0.0, 0.5, 0.0, 2.0, 0.5)  # the mapping frames and heatmaps use
    aligned = difference(0.5)
    assert aligned < 1.5 and aligned < difference(0.0) and aligned < difference(1.0)


def _top1(output: Path) -> list[tuple[int, bool]]:
    from graspbag.io.outputs import HYPOTHESES, records

    return [
        (r["hypotheses"][0]["index"], r["hypotheses"][0]["valid"]) for _, _, r in records(output, HYPOTHESES)
    ]


def test_a_run_decodes_reduced_and_still_writes_heatmaps_at_the_images_size(tmp_path: Path) -> None:
    """640x480 JPEG frames through the demo model (350 px crop, 128 px input): decoded at 1/2 unless
    ``--full-decode``; the heatmap is the image's size either way, the metadata says which, and the
    top-ranked hypothesis is mostly the same one."""
    from graspbag.bench.common import synthetic_recording
    from graspbag.io.outputs import run_metadata
    from graspbag.io.recordings import open_recording

    rec = synthetic_recording(tmp_path / "in.mcap", 12)
    outputs = {}
    for mode, extra in (("reduced", ()), ("full", ("--full-decode",))):
        out = tmp_path / f"{mode}.mcap"
        result, summary = graspbag_run(rec, out, "demo", "--precision", "fp32", *extra)
        assert result.exit_code == 0, result.output
        assert summary["frames_ok"] == 12
        assert json.loads(run_metadata(out)["graspbag.run"]["preprocess"])["jpeg_decode"] == (
            "full" if mode == "full" else "reduced where the crop allows"
        )
        with open_recording(out) as o:
            heatmaps = [m for m in o.messages() if m.channel.topic.endswith("/heatmap")]
            assert len(heatmaps) == 12
            from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

            msg = CompressedImage()
            msg.ParseFromString(heatmaps[0].data)
            assert simplejpeg.decode_jpeg_header(msg.data)[:2] == (480, 640)
        outputs[mode] = _top1(out)
    same = np.mean([a == b for a, b in zip(outputs["reduced"], outputs["full"], strict=True)])
    assert same >= 0.75, outputs
