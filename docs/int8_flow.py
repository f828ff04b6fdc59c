"""The int8 flow's two choices measured on a model and the real sample (docs/int8.md's table).

python3 docs/int8_flow.py SAMPLE_DIR [--model cornell-sample] [--noise]

For each variant (the stem quantised or kept fp32; NNCF's full bias correction on one batch, what
``subset_size`` = the number of batches gave, or on every calibration image): the int8 network
calibrated on the sample's images, its top-1 agreement with fp32 (the rectangle metric, as
``graspbag export --int8`` records it) on those images and on their seven turned and flipped
test-time views (inputs it was not calibrated on), the maps' error (max |int8 - fp32| over the
frame's peak, mean over the images), then each network's int8 throughput with two batches in
flight, timed in alternating turns in one process (the machine's speed drifts).

``--noise``: instead, how far the ranking itself tolerates small errors: the fp32 maps of the images
and their views with independent noise of a share of each frame's peak added to every pixel, top-1
agreement with the clean maps, with the template score and with ``--score local``; and the model's
own int8 network's error in the same terms (RMS over the pixels, median) and agreement.
"""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from graspbag.datasets.cornell import read_cornell
from graspbag.model import openvino_engine
from graspbag.model.calibration import calibration_batches
from graspbag.model.checkpoint import int8_agreement, load_model
from graspbag.model.config import Precision
from graspbag.model.inference import tta_views, view_pixels
from graspbag.model.shipped import resolve_model

VARIANTS = {  # name: (stem kept fp32, bias correction on every image)
    "stem int8, bias correction on one batch (until 2026-12-24)": (False, False),
    "stem fp32, bias correction on one batch": (True, False),
    "stem int8, bias correction on every image": (False, True),
    "stem fp32, bias correction on every image (the flow)": (True, True),
}


def other_views(sample: Path, pre: Any) -> list[torch.Tensor]:
    views = []
    for s in read_cornell(sample).samples:
        image = s.read_image()
        views.append(view_pixels(image, tta_views(pre, image.shape[1], image.shape[0], 8), pre.input_px)[1:])
    every = torch.from_numpy(np.concatenate(views))
    return [every[i : i + 8] for i in range(0, len(every), 8)]


def map_error(model: Any, network: Any, batches: list[torch.Tensor]) -> float:
    errors = []
    with torch.no_grad():
        for b in batches:
            f, q = model(b).maps, network(b)
            errors += ((q - f).abs().amax(dim=(1, 2, 3)) / f.abs().amax(dim=(1, 2, 3))).tolist()
    return float(np.mean(errors))


def throughput(networks: dict[str, Any], batch: torch.Tensor, turns: int = 8) -> dict[str, float]:
    def run(network: Any, n: int) -> None:
        for _ in range(n):
            network(batch)

    rates: dict[str, list[float]] = {k: [] for k in networks}
    for _ in range(turns):
        for name, network in networks.items():
            run(network, 2)
            t = time.perf_counter()
            threads = [threading.Thread(target=run, args=(network, 6)) for _ in range(2)]
            for th in threads:
                th.start()
            for th in threads:
                th.join()
            rates[name].append(12 * len(batch) / (time.perf_counter() - t))
    return {k: float(np.median(v)) for k, v in rates.items()}


def noise_tolerance(ckpt: Any, model: Any, inputs: list[torch.Tensor]) -> None:
    from graspbag.core.metric import top1_agreement
    from graspbag.core.ranking import RankingConfig, Score, rank_maps
    from graspbag.core.transforms import Affine

    with torch.no_grad():
        maps = torch.cat([model(b).maps for b in inputs]).numpy()
        int8 = ckpt.build_for(Precision.INT8) if ckpt.int8_openvino is not None else None
        quantised = torch.cat([int8(b) for b in inputs]).numpy() if int8 is not None else None

    def tops(m: np.ndarray, score: Score) -> list[Any]:
        ranked = rank_maps(m, ckpt.ranking(RankingConfig(score=score)))
        return [h[0].grasp for h in ranked.all_hypotheses([Affine.identity()] * len(m))]

    peak = np.abs(maps).max(axis=(1, 2, 3), keepdims=True)
    if quantised is not None:  # the model's own int8 network, in the same terms
        rms = np.sqrt(((quantised - maps) ** 2).mean(axis=(1, 2, 3))) / peak[:, 0, 0, 0]
        print(f"its int8 network's error: {100 * float(np.median(rms)):.2f} % of the peak (RMS, median)")
    for score in (Score.TEMPLATE, Score.LOCAL):
        clean, rng = tops(maps, score), np.random.default_rng(0)
        if quantised is not None:
            agreement = top1_agreement(clean, tops(quantised, score))
            print(f"--score {score.value}: its int8 network's top-1 agreement {agreement:.3f}")
        for share in (0.002, 0.005, 0.01, 0.02):
            noisy = maps + rng.normal(0.0, share, maps.shape).astype(np.float32) * peak
            agreement = top1_agreement(clean, tops(noisy, score))
            print(
                f"--score {score.value}, noise {100 * share:.1f} % of the peak: top-1 agreement "
                f"{agreement:.3f} ({len(maps)} maps)"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sample", type=Path)
    parser.add_argument("--model", default="cornell-sample")
    parser.add_argument("--noise", action="store_true", help="the ranking's tolerance of noise instead")
    args = parser.parse_args()
    ckpt = load_model(resolve_model(args.model))
    model, pre = ckpt.build().eval(), ckpt.preprocess()
    batches = list(calibration_batches(args.sample, pre, 64))
    views = other_views(args.sample, pre)
    if args.noise:
        noise_tolerance(ckpt, model, batches + views)
        return
    networks = {}
    print(f"{args.model}: {sum(map(len, batches))} calibration images, {sum(map(len, views))} other views")
    print("| variant | agreement, its images | agreement, other views | map error | int8 frames/s |")
    print("|---|---|---|---|---|")
    rows = []
    for name, (stem, every) in VARIANTS.items():
        q, _ = openvino_engine.quantise(model, ckpt.config.input_px, batches, stem, every)
        ir = openvino_engine.to_bytes(q)
        mine = int8_agreement(ckpt, model, ir, batches)
        other = int8_agreement(ckpt, model, ir, views)
        network = openvino_engine.Network(openvino_engine.from_bytes(ir), Precision.INT8, streams=2)
        networks[name] = network
        rows.append((name, mine, other, map_error(model, network, batches)))
    rates = throughput(networks, batches[0])
    for name, mine, other, error in rows:
        print(f"| {name} | {mine:.2f} | {other:.3f} | {error:.3f} | {rates[name]:.1f} |")


if __name__ == "__main__":
    main()
