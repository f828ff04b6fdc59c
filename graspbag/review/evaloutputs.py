"""What an evaluation shows besides its table: a PNG figure per image (ground truth, hypotheses, the
top-1 judged, the maps best first) and an MCAP of predictions against ground truth for the viewer."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from graspbag.core.transforms import Affine
from graspbag.datasets.preprocess import PreprocessConfig
from graspbag.io.files import write_image
from graspbag.io.outputs import hypothesis_record
from graspbag.review.results import ImageResult


def colour_maps(maps: NDArray[np.float32], size: int) -> NDArray[np.uint8]:
    """Maps ``(M, m, m)`` side by side, each coloured (turbo) and resized to ``size``: BGR uint8."""
    import cv2

    tiles = []
    for m in maps:
        v = np.clip(m / max(float(m.max()), 1e-6), 0, 1)
        tile = cv2.applyColorMap((v * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
        tiles.append(cv2.resize(tile, (size, size), interpolation=cv2.INTER_NEAREST))
    return np.hstack(tiles)


def save_figures(results: Sequence[ImageResult], out_dir: str | Path, pre: PreprocessConfig) -> list[Path]:
    """PNG per image: ground truth (green), hypotheses (yellow), top-1 (magenta; red when wrong), maps."""
    import cv2

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for r in results:
        if r.maps is None:
            continue
        image = r.sample.read_image()[:, :, ::-1].copy()
        h, w = image.shape[:2]
        to_view = pre.to_input(w, h)
        size = pre.input_px * 2
        view = cv2.warpAffine(
            image,
            to_view.matrix * 2 + np.array([[0, 0, 0.5], [0, 0, 0.5]]),  # 2x, pixel centres kept
            (size, size),
            flags=cv2.INTER_LINEAR,
        )

        def draw(
            corners: NDArray[np.float64],
            colour: tuple[int, int, int],
            thickness: int,
            view: Any = view,
            to_view: Affine = to_view,
        ) -> None:
            pts = (to_view.apply(corners) + 0.5) * 2 - 0.5
            cv2.polylines(
                view, [np.round(pts * 4).astype(np.int32)], True, colour, thickness, cv2.LINE_AA, shift=2
            )

        for c in r.sample.positives:
            draw(c, (60, 200, 60), 1)
        for h_ in r.hypotheses[1:]:
            if h_.grasp is not None:
                draw(h_.grasp.corners(), (0, 220, 255), 1)
        top = r.hypotheses[0]
        if top.grasp is not None:
            draw(top.grasp.corners(), (255, 0, 255) if r.correct[0] else (0, 0, 255), 2)
        label = f"{r.sample.name} {r.sample.object_name or ''} top-1 {'ok' if r.correct[0] else 'wrong'}"
        cv2.putText(view, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        # The view on top, the M maps (best first) in a row under it, as wide as the view.
        # (one map: a quality-map model's, under every hypothesis)
        ranked = r.maps if len(r.maps) == 1 else r.maps[[h.index for h in r.hypotheses]]
        strip = colour_maps(ranked, size // len(ranked))
        canvas = np.zeros((size + strip.shape[0], size, 3), np.uint8)
        canvas[:size] = view
        canvas[size:, : strip.shape[1]] = strip
        path = out / f"{r.sample.name}.png"
        write_image(path, canvas, "figure")
        written.append(path)
    return written


def write_eval_mcap(results: Sequence[ImageResult], path: str | Path, force: bool = False) -> int:
    """Predictions against ground truth for Foxglove: image, annotations and a JSON record per image."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations

    from graspbag.io.annotate import CYAN, GREEN, RED, YELLOW, compressed_image, line_loop, text
    from graspbag.io.mcapwriter import McapOutput

    with McapOutput(path, force=force) as mcap:
        img_ch = mcap.protobuf_channel("/evaluate/image", CompressedImage)
        ann_ch = mcap.protobuf_channel("/evaluate/annotations", ImageAnnotations)
        res_ch = mcap.json_channel("/evaluate/results", "eval_result")
        mcap.metadata("graspbag.overlays", {"/evaluate/annotations": "/evaluate/image"})
        for i, r in enumerate(results):
            t = 1_300_000_000 * 10**9 + i * 100_000_000
            image = r.sample.read_png()  # a Cornell MCAP's bytes may be JPEG (convert cornell --jpeg)
            kind = "jpeg" if image.startswith(b"\xff\xd8") else "png"
            mcap.write_proto(img_ch, t, compressed_image(image, kind, t, "camera"))
            points = [line_loop(c, GREEN, t, 1.0) for c in r.sample.positives]
            for k, h in enumerate(r.hypotheses):
                if h.grasp is not None:
                    colour = (CYAN if r.correct[k] else RED) if k == 0 else YELLOW
                    points.append(line_loop(h.grasp.corners(), colour, t, 3.0 if k == 0 else 1.0))
            texts = [text(8, 8, f"{r.sample.name} top-1 {'correct' if r.correct[0] else 'wrong'}", t)]
            mcap.write_proto(ann_ch, t, ImageAnnotations(points=points, texts=texts))
            mcap.write_json(
                res_ch,
                t,
                {
                    "image_id": r.sample.image_id,
                    "top1_correct": r.correct[0],
                    "hypotheses": [
                        hypothesis_record(h, c) for h, c in zip(r.hypotheses, r.correct, strict=True)
                    ],
                },
            )
    return len(results)
