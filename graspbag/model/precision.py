"""Which forward-pass precisions this machine computes, decided from the hardware, never by crashing.

The CPUs graspbag runs on vary: Intel parts with AMX or AVX-512 BF16 compute bf16 convolutions natively
(fast); parts with AVX-512BW/VL/DQ emulate them in oneDNN (correct, slower than fp32); AVX2-only parts
(many AMD EPYC) have no bf16 convolution kernel at all, and oneDNN raises when the fused engine packs a
bf16 weight. bf16 support is therefore decided by one trial pack of a tiny weight through the same oneDNN
op the fused engine uses (:func:`graspbag.model.fastpath.optimise_for_inference`), once per process, and the
torch capability flags only decide whether bf16 is the *default*.
"""

from __future__ import annotations

import contextlib
import functools
import os
from dataclasses import dataclass
from typing import Any

import torch

from graspbag.model.config import Precision
from graspbag.model.config import PrecisionUnavailable as PrecisionUnavailable  # re-exported
from graspbag.model.hardware import cpu_capability as cpu_capability  # re-exported
from graspbag.model.hardware import cpu_id
from graspbag.model.hardware import cpu_model as cpu_model  # re-exported


@dataclass(frozen=True, slots=True)
class Support:
    """Whether a precision runs here, and the hardware fact that decides it."""

    ok: bool
    reason: str


def _flag(name: str) -> bool:
    return bool(getattr(torch.cpu, name, lambda: False)())


def native_bf16() -> bool:
    """AMX tiles or AVX-512 BF16: bf16 convolutions run in hardware (faster than fp32)."""
    return _flag("_is_amx_tile_supported") or _flag("_is_avx512_bf16_supported")


@functools.cache
def cpu_bf16() -> Support:
    """Whether bf16 convolutions run on this CPU: one trial pack of a tiny bf16 weight through oneDNN
    (what the fused engine does with every weight), cached for the process."""
    where = f"{cpu_model()} (torch CPU capability {cpu_capability()})"
    mkldnn = bool(torch.backends.mkldnn.is_available())  # type: ignore[no-untyped-call]
    if not mkldnn or not hasattr(torch._C._nn, "mkldnn_reorder_conv2d_weight"):
        return Support(False, f"{where}: this torch has no oneDNN bf16 convolutions")
    try:
        weight = torch.zeros(8, 8, 3, 3, dtype=torch.bfloat16)
        torch._C._nn.mkldnn_reorder_conv2d_weight(  # type: ignore[call-arg]
            weight.to_mkldnn(), [1, 1], [1, 1], [1, 1], 1, [1, 8, 8, 8]
        )
    except (RuntimeError, TypeError) as err:  # TypeError: a torch whose private op changed its call
        detail = str(err).split("\n", 1)[0]
        return Support(False, f"{where} has no bf16 convolution kernels ({detail})")
    kind = "native (AMX or AVX-512 BF16)" if native_bf16() else "emulated (AVX-512BW/VL/DQ, slower than fp32)"
    return Support(True, f"{where}: bf16 convolutions {kind}")


def cpu_int8() -> Support:
    """Whether this CPU runs int8 networks: OpenVINO's CPU plugin, where it is installed and reports
    INT8 (every x86-64 CPU with AVX2; VNNI and AMX make it faster)."""
    from graspbag.model import openvino_engine

    ok, why = openvino_engine.support(Precision.INT8)
    return Support(ok, why)


def support(device: torch.device, precision: Precision | str) -> Support:
    """Whether ``precision`` runs on ``device``, and why."""
    precision = Precision(precision)
    if precision is Precision.FP32:
        return Support(True, "fp32 runs everywhere")
    if device.type == "cuda":
        if precision is Precision.INT8:
            return Support(False, "int8 runs on the CPU (in OpenVINO); on CUDA use fp16")
        return Support(True, f"{precision.value} on CUDA")
    if device.type != "cpu":
        return Support(False, f"{precision.value} is supported on cpu and cuda devices, not {device.type}")
    if precision is Precision.FP16:
        return Support(False, "fp16 autocast is for CUDA; on the CPU use bf16 (where the CPU has it) or fp32")
    if precision is Precision.INT8:
        return cpu_int8()
    return cpu_bf16()


def available(device: torch.device) -> tuple[Precision, ...]:
    """The precisions ``device`` computes, fp32 first."""
    return tuple(p for p in Precision if support(device, p).ok)


def check(device: torch.device, precision: Precision | str) -> Precision:
    """``precision`` when ``device`` computes it, else :class:`PrecisionUnavailable` naming the
    hardware and the precisions there are."""
    precision = Precision(precision)
    found = support(device, precision)
    if not found.ok:
        names = ", ".join(p.value for p in available(device))
        raise PrecisionUnavailable(
            f"--precision {precision.value} is not available on {device.type}: {found.reason}; "
            f"this machine has: {names}"
        )
    return precision


def default_precision(device: torch.device) -> Precision:
    """fp16 on CUDA; bf16 on CPUs that compute it natively (AMX or AVX-512 BF16) and pack it; fp32
    elsewhere (bf16 emulated on AVX-512 is slower than fp32)."""
    if device.type == "cuda":
        return Precision.FP16
    if device.type == "cpu" and native_bf16() and cpu_bf16().ok:
        return Precision.BF16
    return Precision.FP32


def autocast(device: torch.device, precision: Precision | str) -> contextlib.AbstractContextManager[Any]:
    """Reduced-precision autocast for the forward pass (a no-op for fp32); a precision the device
    lacks is :class:`PrecisionUnavailable`."""
    precision = check(device, precision)
    if precision in (Precision.FP32, Precision.INT8):  # int8: OpenVINO's network, not autocast
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=precision.dtype)


def machine(device: torch.device | None = None) -> dict[str, Any]:
    """What a figure was measured on: CPU model and capability, bf16 support, threads, the device."""
    bf16 = cpu_bf16()
    ident = cpu_id()
    out: dict[str, Any] = {
        "cpu": cpu_model(),
        "cpu_vendor": ident.vendor if ident else None,
        "cpu_family": ident.family if ident else None,
        "cpu_model_number": ident.model if ident else None,
        "cpu_generation": ident.generation if ident else None,
        "cpu_capability": cpu_capability(),
        "cpu_bf16": bf16.ok,
        "cpu_bf16_native": native_bf16(),
        "cpu_bf16_reason": bf16.reason,
        "cpu_cores": os.cpu_count(),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
    }
    from graspbag.model import openvino_engine
    from graspbag.model.fastpath import _mkldnn_probe

    out["fused_kernels"] = (
        "oneDNN packed weights, fused post-ops"
        if _mkldnn_probe() is None
        else (f"F.conv2d (the public path): {_mkldnn_probe()}")
    )
    if openvino_engine.installed():
        out["openvino"] = openvino_engine.version()
        out["openvino_cpu_capabilities"] = sorted(openvino_engine.capabilities())
    if device is not None and device.type == "cuda":
        out["gpu"] = torch.cuda.get_device_name(device)
    return out
