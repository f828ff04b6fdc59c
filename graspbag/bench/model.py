"""``graspbag bench model``: the FCRN against a bare ResNet-50 and the fast decoder against the naive
one, each precision the machine has, in one run."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from graspbag.bench.common import (
    bench_precisions,
    interleaved_median_ms,
    machine,
    skipped,
)


def _forward(module: Any, x: Any, device: Any, precision: str) -> Callable[[], None]:
    import torch

    from graspbag.model.precision import autocast

    def run() -> None:
        with torch.inference_mode(), autocast(device, precision):
            module(x)
        if device.type == "cuda":
            torch.cuda.synchronize()

    return run


def _fast_and_naive(config: Any) -> tuple[Any, Any]:
    """The FCRN of ``config`` with the fast up-projection and with the naive one, the same weights in
    both decoders (the naive 5x5 kernels carry the fast form's sub-kernels)."""
    import dataclasses

    import torch

    from graspbag.model.network import FastUpConv, Fcrn

    fast = Fcrn(config).eval()
    naive = Fcrn(dataclasses.replace(config, fast_upprojection=False)).eval()
    fast_state = fast.decoder.state_dict()
    with torch.no_grad():
        for key, value in naive.decoder.state_dict().items():
            if key in fast_state:
                fast_state[key].copy_(value)
        for slow_block, fast_block in zip(naive.decoder, fast.decoder, strict=True):
            for name in ("up1", "up_skip"):
                fast_conv: FastUpConv = getattr(fast_block, name)
                fast_conv.load_from_5x5(getattr(slow_block, name).conv.weight)
    return fast, naive


def _onnxruntime(model: Any, input_px: int) -> Any:
    """The FCRN in onnxruntime as ``--engine onnxruntime`` runs it (the ``export --onnx`` graph, the CPU
    provider, torch's threads); None when the onnx extra is not installed."""
    from graspbag.model import onnxruntime_engine

    if not onnxruntime_engine.installed():
        return None
    from graspbag.model.deployform import onnx_bytes

    return onnxruntime_engine.Network(onnx_bytes(model.cpu().eval(), input_px))


def _openvino(model: Any, input_px: int, precisions: list[str], images: Any) -> dict[str, Any]:
    """The FCRN in OpenVINO at each of ``precisions`` it runs here (int8: NNCF-quantised on four
    batches of random pixels: a bench times speed), as ``{precision: network}``; empty without it."""
    from graspbag.model import openvino_engine as ove

    if not ove.installed():
        return {}
    out: dict[str, Any] = {}
    for p in precisions:
        if not ove.support(p)[0]:
            continue
        if p == "int8":
            import torch

            calibration = [torch.randint(0, 256, images.shape, dtype=torch.uint8) for _ in range(4)]
            out[p] = ove.Network(ove.quantise(model, input_px, calibration)[0], p)
        else:
            out[p] = ove.Network(ove.convert(model, input_px), p)
    return out


def _peer_forwards(
    pristine: Any, input_px: int, wanted: list[str], images: Any, ort_net: Any
) -> dict[str, Callable[[], Any]]:
    """The FCRN's forward in OpenVINO at each precision of ``wanted`` it has here, and in onnxruntime
    (fp32) when ``ort_net`` is given, on the same pixels, to be timed in the same turns."""
    import functools

    import torch

    pixels = images.to("cpu", torch.uint8).contiguous()
    fns: dict[str, Callable[[], Any]] = {}
    for p, net in _openvino(pristine, input_px, wanted, pixels).items():
        fns[f"fcrn_openvino_{p}"] = functools.partial(net, pixels)
    if ort_net is not None:
        fns["fcrn_onnxruntime_fp32"] = functools.partial(ort_net, pixels)
    return fns


def _by_engine(
    ms: dict[str, float], precision: str, fused_precisions: list[str]
) -> tuple[dict[str, float], dict[str, dict[str, float]]]:
    """The FCRN's times by precision (int8's from OpenVINO, its one engine) and by engine."""
    by_precision = {precision: ms["fcrn"], **{p: ms[f"fcrn_{p}"] for p in fused_precisions}}
    if "fcrn_openvino_int8" in ms:
        by_precision["int8"] = ms["fcrn_openvino_int8"]
    by_engine: dict[str, dict[str, float]] = {"fused": {p: v for p, v in by_precision.items() if p != "int8"}}
    for key, v in ms.items():
        if key.startswith(("fcrn_openvino_", "fcrn_onnxruntime_")):
            _, name, p = key.split("_")
            by_engine.setdefault(name, {})[p] = v
    return by_precision, by_engine


def _decoder_outputs(fast: Any, naive: Any, feats: Any, dev: Any, precision: str) -> tuple[Any, Any]:
    """The fast decoder's maps at ``precision`` and the naive one's in fp32, for their difference."""
    import torch

    from graspbag.model.precision import autocast

    with torch.inference_mode():
        with autocast(dev, precision):
            a = fast(feats).float()
        return a, naive(feats.float()).float()


def _peers(engine: str, dev: Any) -> list[str]:
    """The runtimes timed beside the fused engine: on the CPU only; ``auto`` is timed as ``all``."""
    both = ["openvino", "onnxruntime"]
    return {"openvino": ["openvino"], "all": both, "auto": both}.get(engine, []) if dev.type == "cpu" else []


def _auto(
    model: Any, dev: Any, batch_size: int, by_engine: dict[str, dict[str, float]], precision: str | None
) -> dict[str, Any]:
    """What ``--engine auto`` chooses for ``model`` here (its own measurement, at ``precision`` or any),
    and that choice's time in the bench's interleaved turns against the best of every engine there."""
    import hashlib

    from graspbag.model.autoengine import choose
    from graspbag.model.checkpoint import Checkpoint

    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    digest = hashlib.sha256(b"".join(v.numpy().tobytes()[:4096] for v in state.values())).hexdigest()
    ckpt = Checkpoint(model.config, state, sha256=f"bench-{digest}")
    from graspbag.model.config import Precision

    wanted = None if precision is None else Precision(precision)
    # one batch at a time, as this bench times every engine (a run times OpenVINO with its batches in
    # flight, so where OpenVINO and another engine are close a run may choose otherwise)
    choice = choose(ckpt, dev, wanted, batch_size, model.config.input_px, in_flight=1)
    timed = {f"{e} {p}": v / batch_size for e, each in by_engine.items() for p, v in each.items()}
    # auto's own candidates (the bench's int8 network, quantised on random pixels, is not one: a model
    # becomes an int8 candidate through export --int8 and its measured agreement)
    eligible = {k: v for k, v in timed.items() if k in choice.ms_per_frame or k == choice.name}
    best = min(eligible, key=eligible.__getitem__)
    mine = timed.get(choice.name, float("nan"))
    return {
        "choice": choice.as_dict(),
        "ms_per_frame": round(mine, 3),
        "best": best,
        "best_ms_per_frame": round(timed[best], 3),
        "of_best": round(timed[best] / mine, 3),  #: 1.0: auto chose the best of its candidates here
        "best_of_all": min(timed, key=timed.__getitem__),
    }


def _engine_tables(
    by_precision: dict[str, float], by_engine: dict[str, dict[str, float]], first: str, batch_size: int
) -> dict[str, Any]:
    """The FCRN's ms per frame by precision and by engine, and the speed-ups over the first precision
    and over fused fp32 (none without it), from one run's medians per batch."""
    reference = by_engine["fused"].get("fp32")
    return {
        "fcrn_ms_per_frame_by_precision": {p: round(v / batch_size, 3) for p, v in by_precision.items()},
        "speedup_over_first": {p: round(by_precision[first] / v, 3) for p, v in by_precision.items()},
        "fcrn_ms_per_frame_by_engine": {
            e: {p: round(v / batch_size, 3) for p, v in each.items()} for e, each in by_engine.items()
        },
        "speedup_over_fused_fp32": {
            f"{e} {p}": round(reference / v, 3) for e, each in by_engine.items() for p, v in each.items()
        }
        if reference
        else {},
    }


def bench_model(
    batch_size: int = 4,
    precision: str = "auto",
    hypotheses: int = 10,
    input_px: int = 256,
    backbone: str = "resnet50",
    encoder_stages: int = 4,
    channels_last: bool = True,
    repeats: int = 5,
    warmup: int = 2,
    device: str = "auto",
    engine: str = "fused",
) -> dict[str, Any]:
    """Bare torchvision ResNet-50 against the full FCRN, and the decoder fast against naive, in one run.

    Every module is timed through the same ``engine`` (:class:`~graspbag.model.inference.Engine`): with
    ``fused`` the ResNet-50 baseline and the naive decoder are folded and packed exactly like the FCRN
    and the fast decoder, so the ratios compare the networks, not the engines. The naive decoder is also
    timed as plain eager modules under autocast (``decoder_naive_eager_ms``): the textbook reference.
    With ``compiled`` the warm-up includes the compilation. A precision the device lacks is
    :func:`skipped`, not timed. With ``openvino`` the modules run fused and the FCRN also in OpenVINO at
    every precision it has here; with ``all`` in OpenVINO and onnxruntime (those installed) too, all in
    the same turns: ``fcrn_ms_per_frame_by_engine`` and ``speedup_over_fused_fp32``."""
    import copy

    import torch
    import torchvision

    from graspbag.model.config import ModelConfig, Precision
    from graspbag.model.fastpath import optimise_for_inference
    from graspbag.model.inference import Engine, compile_for_inference, resolve_device
    from graspbag.model.precision import cpu_model

    dev = resolve_device(device)
    measured, lacking = bench_precisions(dev, precision)
    if not measured:
        [(chosen, why)] = lacking.items()
        return skipped("model", dev, chosen, why)
    precision = measured[0]
    peers = _peers(engine, dev)
    mode = Engine.FUSED if engine in ("openvino", "all", "auto") else Engine(engine)
    torch.manual_seed(0)
    fmt = torch.channels_last if channels_last or mode is Engine.FUSED else torch.contiguous_format
    config = ModelConfig(backbone, encoder_stages, hypotheses, input_px)
    fast, naive = _fast_and_naive(config)
    resnet = torchvision.models.resnet50(weights=None).eval()
    pristine = copy.deepcopy(fast)  # the engine folds the modules it packs: the peer runtimes start here
    ort_net = _onnxruntime(pristine, input_px) if "onnxruntime" in peers else None
    for m in (fast, naive, resnet):
        m.to(dev).to(memory_format=fmt)
    images = (torch.rand(batch_size, 3, input_px, input_px, device=dev) * 255).contiguous(memory_format=fmt)
    normalised = fast.normalise(images).contiguous(memory_format=fmt)
    with torch.inference_mode():
        feats = fast.forward_features(normalised).contiguous(memory_format=fmt)
    dtype = Precision(precision).dtype

    def prepare(module: Any) -> Any:
        if mode is Engine.FUSED:
            return optimise_for_inference(module, dtype)
        return compile_for_inference(module) if mode is Engine.COMPILED else module

    fast_decoder = prepare(fast.decoder)
    fns: dict[str, Callable[[], None]] = {
        "resnet": _forward(prepare(resnet), normalised, dev, precision),
        "fcrn": _forward(prepare(fast), images, dev, precision),
        "fast": _forward(fast_decoder, feats, dev, precision),
        "naive": _forward(prepare(naive.decoder), feats, dev, precision),
    }
    if mode is not Engine.EAGER:
        fns["naive_eager"] = _forward(naive.decoder, feats, dev, precision)
    fused_precisions = [p for p in measured[1:] if p != "int8"]  # int8 runs in OpenVINO
    for p in fused_precisions:  # the FCRN in every other precision, timed in the same turns
        fns[f"fcrn_{p}"] = _forward(optimise_for_inference(fast, Precision(p).dtype), images, dev, p)
    wanted = measured if "openvino" in peers else (["int8"] if "int8" in measured else [])
    fns |= _peer_forwards(pristine, input_px, wanted, images, ort_net) if dev.type == "cpu" else {}
    ms = interleaved_median_ms(fns, repeats, max(warmup, 1 if mode is Engine.COMPILED else 0))
    by_precision, by_engine = _by_engine(ms, precision, fused_precisions)
    only = None if len(measured) > 1 else measured[0]  # auto chooses among the precisions timed here
    auto = _auto(pristine, dev, batch_size, by_engine, only) if engine == "auto" else None
    resnet_ms, fcrn_ms, dec_fast, dec_naive = ms["resnet"], ms["fcrn"], ms["fast"], ms["naive"]
    dec_naive_eager = ms.get("naive_eager", dec_naive)
    a, b = _decoder_outputs(fast_decoder, naive.decoder, feats, dev, precision)
    threads = torch.get_num_threads()
    return {
        "bench": "model",
        "device": str(dev),
        "device_name": torch.cuda.get_device_name(dev) if dev.type == "cuda" else cpu_model(),
        "threads": threads,
        "precision": precision,
        "measured": measured,
        "skipped": lacking,
        "machine": machine(dev),
        "engine": mode.value,
        **_engine_tables(by_precision, by_engine, precision, batch_size),
        "batch_size": batch_size,
        "input_px": input_px,
        "hypotheses": hypotheses,
        "backbone": backbone,
        "encoder_stages": encoder_stages,
        "channels_last": fmt is torch.channels_last,
        "fcrn_ms_per_frame": round(fcrn_ms / batch_size, 3),
        "resnet50_ms_per_frame": round(resnet_ms / batch_size, 3),
        "ratio": round(fcrn_ms / resnet_ms, 3),
        "decoder_fast_ms": round(dec_fast / batch_size, 3),
        "decoder_naive_ms": round(dec_naive / batch_size, 3),
        "decoder_speedup": round(dec_naive / dec_fast, 3),
        "decoder_naive_eager_ms": round(dec_naive_eager / batch_size, 3),
        "decoder_speedup_vs_eager_naive": round(dec_naive_eager / dec_fast, 3),
        "decoder_max_abs_diff": float((a - b).abs().max()),
        "decoder_max_abs": float(b.abs().max()),
        "auto": auto,
    }
