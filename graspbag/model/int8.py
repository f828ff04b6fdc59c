"""int8 inference on the CPU: post-training static quantisation of the FCRN, calibrated on images the
user names, run by torch's x86 int8 kernels (fbgemm and oneDNN).

The flow is torch's FX graph mode (``torch.ao.quantization.quantize_fx``) with the ``x86`` backend's
default mapping: per-channel symmetric int8 weights, per-tensor affine uint8 activations with
histogram observers, convolution + batch norm + ReLU fused, the input quantised after the network's
own normalisation and the maps dequantised at the end (the ranking reads fp32). Why this flow:

- the PT2E flow (``torch.export`` + ``X86InductorQuantizer``) runs int8 only after Inductor compiles
  the graph: a compile wait at every load (or an AOTInductor build at export, a CPU-specific library);
- eager mode needs quant stubs and hand fusion written into the network;
- FX traces the network as it is and converts it to quantised modules that run at once; it and the
  quantised tensors it stores are deprecated in torch in favour of torchao's PT2E flow, so the flow
  lives here alone, and its deprecation warnings are silenced by message.

An exported int8 checkpoint stores the converted graph's state dict (quantised tensors, loaded with
``weights_only``); loading re-traces the network and converts it unobserved, then loads that state:
no compilation.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Iterable
from typing import Any

import torch

from graspbag.errors import ConfigError
from graspbag.model.config import ModelConfig
from graspbag.model.network import Fcrn

BACKEND = "x86"
FLOW = "torch.ao FX graph mode, static post-training quantisation, x86 backend default mapping"

for _message in (
    r".*quantized tensor creation functions.*deprecated.*",
    r".*reduce_range will be deprecated.*",
    r".*torch\.ao\.quantization is deprecated.*",
    r".*must run observer before calling calculate_qparams.*",
    r".*TypedStorage is deprecated.*",  # loading quantised tensors
):
    warnings.filterwarnings("ignore", message=_message)


def _mapping() -> Any:
    """The x86 default, but the fast up-projection's interleave (``torch.stack`` of four convolutions'
    outputs, each with its own int8 scale) runs on dequantised values: a quantised stack would put them
    all on one scale without requantising (torch warns of "large numerical inaccuracies")."""
    from torch.ao.quantization import get_default_qconfig_mapping

    return get_default_qconfig_mapping(BACKEND).set_object_type(torch.stack, None)


def _example(config: ModelConfig) -> tuple[torch.Tensor]:
    return (torch.zeros(1, 3, config.input_px, config.input_px, dtype=torch.uint8),)


def _engine() -> None:
    if torch.backends.quantized.engine != BACKEND:
        torch.backends.quantized.engine = BACKEND


def quantise(model: Fcrn, batches: Iterable[torch.Tensor]) -> tuple[torch.nn.Module, int]:
    """The int8 network of ``model`` calibrated on ``batches`` of ``(B, 3, S, S)`` uint8 images, and
    how many images calibrated it."""
    from torch.ao.quantization.quantize_fx import convert_fx, prepare_fx

    _engine()
    prepared = prepare_fx(copy.deepcopy(model).cpu().eval(), _mapping(), _example(model.config))
    images = 0
    with torch.no_grad():
        for batch in batches:
            prepared(batch)
            images += len(batch)
    if images == 0:
        raise ConfigError("no calibration images: int8 ranges are measured on the images you name")
    return convert_fx(prepared), images


def build(config: ModelConfig, state: dict[str, Any]) -> torch.nn.Module:
    """The int8 network of an exported checkpoint: traced and converted unobserved, then its state."""
    from torch.ao.quantization.quantize_fx import convert_fx, prepare_fx

    _engine()
    graph = convert_fx(prepare_fx(Fcrn(config).eval(), _mapping(), _example(config)))
    graph.load_state_dict(state, strict=True)
    return graph.eval()
