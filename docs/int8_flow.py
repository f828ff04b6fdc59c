"""The int8 flow's two choices measured on a model and the real sample (docs/int8.md's table).

python3 docs/int8_flow.py SAMPLE_DIR [--model cornell-sample] [--noise | --restore | --decoder]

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

``--restore``: two ways past the near-ties, measured: NNCF's accuracy control (layers reverted to fp32,
greedily, until the agreement on half of the other views is within 0.01 of fp32's), its agreement on
the views it tuned on, the other half and the 50 images, and its frames/s beside the flow's; and a
cascade that reruns in fp32 the frames whose int8 margin (the best rival grasp's template misfit minus
the top's) is under a threshold: the share rerun and the agreement it would reach.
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
    from graspbag.core.ranking import Score

    with torch.no_grad():
        maps = torch.cat([model(b).maps for b in inputs]).numpy()
        int8 = ckpt.build_for(Precision.INT8) if ckpt.int8_openvino is not None else None
        quantised = torch.cat([int8(b) for b in inputs]).numpy() if int8 is not None else None

    peak = np.abs(maps).max(axis=(1, 2, 3), keepdims=True)
    if quantised is not None:  # the model's own int8 network, in the same terms
        rms = np.sqrt(((quantised - maps) ** 2).mean(axis=(1, 2, 3))) / peak[:, 0, 0, 0]
        print(f"its int8 network's error: {100 * float(np.median(rms)):.2f} % of the peak (RMS, median)")
    for score in (Score.TEMPLATE, Score.LOCAL):
        clean, rng = _tops(ckpt, maps, score=score), np.random.default_rng(0)
        if quantised is not None:
            agreement = top1_agreement(clean, _tops(ckpt, quantised, score=score))
            print(f"--score {score.value}: its int8 network's top-1 agreement {agreement:.3f}")
        for share in (0.002, 0.005, 0.01, 0.02):
            noisy = maps + rng.normal(0.0, share, maps.shape).astype(np.float32) * peak
            agreement = top1_agreement(clean, _tops(ckpt, noisy, score=score))
            print(
                f"--score {score.value}, noise {100 * share:.1f} % of the peak: top-1 agreement "
                f"{agreement:.3f} ({len(maps)} maps)"
            )


def accuracy_control(ckpt: Any, model: Any, batches: list[torch.Tensor], views: list[torch.Tensor]) -> None:
    import nncf

    from graspbag.core.metric import top1_agreement

    tune, check = views[0::2], views[1::2]
    with torch.no_grad():
        reference = [_tops(ckpt, model(b).maps.numpy()) for b in tune]

    def validate(compiled: Any, items: Any) -> tuple[float, list[float]]:
        per = [top1_agreement(reference[k], _tops(ckpt, np.asarray(compiled(x)[0]))) for k, x in items]
        return float(np.mean(per)), per

    float_model = openvino_engine.convert(model, ckpt.config.input_px)
    restored = nncf.quantize_with_accuracy_control(
        float_model,
        nncf.Dataset([b.numpy() for b in batches]),
        nncf.Dataset(list(enumerate(b.numpy() for b in tune)), lambda item: item[1]),
        validate,
        max_drop=0.01,
        subset_size=openvino_engine.BIAS_CORRECTION_SHARE * len(batches),
        fast_bias_correction=False,
        ignored_scope=nncf.IgnoredScope(
            names=openvino_engine.stem_convolutions(float_model, ckpt.config.input_px),
            patterns=[openvino_engine.KEEP_FLOAT],
            validate=False,
        ),
        advanced_accuracy_restorer_parameters=nncf.AdvancedAccuracyRestorerParameters(
            max_num_iterations=16, ranking_subset_size=12
        ),
    )
    networks, irs = (
        {},
        {"the flow": ckpt.int8_openvino, "accuracy control": openvino_engine.to_bytes(restored)},
    )
    for name, ir in irs.items():
        agreements = [int8_agreement(ckpt, model, ir, s) for s in (tune, check, batches)]
        print(
            f"{name}: agreement on the views tuned on / the other views / its images: "
            + " / ".join(f"{a:.3f}" for a in agreements)
        )
        networks[name] = openvino_engine.Network(openvino_engine.from_bytes(ir), Precision.INT8, streams=2)
    print("int8 frames/s:", {k: round(v, 1) for k, v in throughput(networks, batches[0]).items()})


def _tops(ckpt: Any, maps: np.ndarray, with_margin: bool = False, score: Any = None) -> list[Any]:
    """Each frame's top-1 grasp under ``score`` (the template's by default); with ``with_margin``, with
    the best rival grasp's misfit minus its own."""
    from graspbag.core.metric import is_correct
    from graspbag.core.ranking import RankingConfig, Score, rank_maps
    from graspbag.core.transforms import Affine

    config = ckpt.ranking(RankingConfig(score=score or Score.TEMPLATE))
    ranked = rank_maps(maps, config).all_hypotheses([Affine.identity()] * len(maps))
    if not with_margin:
        return [h[0].grasp for h in ranked]
    out = []
    for hs in ranked:
        top = hs[0].grasp
        rivals = [h.template for h in hs[1:] if h.grasp and top and not is_correct(h.grasp, [top.corners()])]
        out.append((top, min(rivals) - hs[0].template if rivals else np.inf))
    return out


def cascade(ckpt: Any, model: Any, inputs: list[torch.Tensor]) -> None:
    from graspbag.core.metric import top1_agreement

    fp32, int8, margins = [], [], []
    network = ckpt.build_for(Precision.INT8)
    with torch.no_grad():
        for b in inputs:
            fp32 += _tops(ckpt, model(b).maps.numpy())
            tops, m = zip(*_tops(ckpt, network(b).numpy(), with_margin=True), strict=True)
            int8 += tops
            margins += m
    same = np.array([top1_agreement([f], [q]) for f, q in zip(fp32, int8, strict=True)], dtype=bool)
    for threshold in (0.005, 0.01, 0.02, 0.05, 0.08):
        rerun = np.array(margins) < threshold
        print(
            f"cascade, margin under {threshold}: {rerun.mean():.3f} of {len(same)} frames rerun in fp32, agreement {np.mean(same | rerun):.3f} (int8 alone {same.mean():.3f})"
        )


def decoder_kept(ckpt: Any, model: Any, batches: list[torch.Tensor], views: list[torch.Tensor]) -> None:
    import contextlib
    import logging
    import sys

    import nncf

    logging.getLogger("nncf").setLevel(logging.ERROR)

    px = ckpt.config.input_px

    def from_stage(converted: Any, stage: str | None) -> list[str]:
        """The stem's convolutions, and with ``stage`` every convolution from its first on, by the
        names of *this* conversion (NNCF's folded ones, ``Multiply_<n>``, are numbered anew each time)."""
        convs = [
            op.get_friendly_name()
            for op in converted.get_ordered_ops()
            if op.get_type_name() in ("Convolution", "GroupConvolution")
        ]
        start = len(convs) if stage is None else next(i for i, n in enumerate(convs) if f"{stage}.up1." in n)
        return openvino_engine.stem_convolutions(converted, px) + convs[start:]

    probe = openvino_engine.convert(model, px)
    names = [op.get_friendly_name() for op in probe.get_ordered_ops()]
    stages = sorted({int(n.split("decoder.")[1].split(".")[0]) for n in names if ".up1." in n})
    variants = {
        "the flow": None,
        "the last decoder stage fp32 too": f"decoder.{stages[-1]}",
        "the decoder fp32 too": "decoder.0",
    }
    networks = {}
    for name, stage in variants.items():
        converted = openvino_engine.convert(model, px)
        kept = from_stage(converted, stage)
        with contextlib.redirect_stdout(sys.stderr):  # NNCF's log and progress bars
            quantised = nncf.quantize(
                converted,
                nncf.Dataset([b.numpy() for b in batches]),
                subset_size=openvino_engine.BIAS_CORRECTION_SHARE * len(batches),
                fast_bias_correction=False,
                ignored_scope=nncf.IgnoredScope(
                    names=kept, patterns=[openvino_engine.KEEP_FLOAT], validate=False
                ),
            )
        ir = openvino_engine.to_bytes(quantised)
        mine, other = (int8_agreement(ckpt, model, ir, b) for b in (batches, views))
        print(
            f"{name}: {len(kept)} convolutions fp32, agreement its images {mine:.3f}, other views {other:.3f}"
        )
        networks[name] = openvino_engine.Network(openvino_engine.from_bytes(ir), Precision.INT8, streams=2)
    networks["OpenVINO fp32"] = openvino_engine.Network(probe, Precision.FP32, streams=2)
    print("frames/s:", {k: round(v, 1) for k, v in throughput(networks, batches[0]).items()})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sample", type=Path)
    parser.add_argument("--model", default="cornell-sample")
    parser.add_argument("--noise", action="store_true", help="the ranking's tolerance of noise instead")
    parser.add_argument("--restore", action="store_true", help="accuracy control and a cascade instead")
    parser.add_argument("--decoder", action="store_true", help="the decoder's end kept fp32 too, instead")
    args = parser.parse_args()
    ckpt = load_model(resolve_model(args.model))
    model, pre = ckpt.build().eval(), ckpt.preprocess()
    batches = list(calibration_batches(args.sample, pre, 64))
    views = other_views(args.sample, pre)
    if args.noise:
        noise_tolerance(ckpt, model, batches + views)
        return
    if args.restore:
        cascade(ckpt, model, batches + views)
        accuracy_control(ckpt, model, batches, views)
        return
    if args.decoder:
        decoder_kept(ckpt, model, batches, views)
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
