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
import torch.nn.functional as F
from torch import nn

from graspbag.errors import ConfigError
from graspbag.model.config import ModelConfig
from graspbag.model.network import FastUpConv, Fcrn, UpProjection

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


class ShuffleUpConv(nn.Module):
    """A fast up-convolution (:class:`~graspbag.model.network.FastUpConv`) and the batch norm after it
    as one 3x3 convolution to four times the channels and a pixel shuffle: the four sub-kernels sit in
    the 3x3 window at their offsets (the 2-row and 2-column ones at its bottom and right), output
    channel ``4c + 2p + q`` is sub-pixel ``(p, q)`` of channel ``c``. The same map in fp32; in int8 the
    four outputs share one scale (four separately quantised outputs interleaved by ``torch.stack``
    would not), and one large convolution runs faster than four small ones."""

    def __init__(self, up: FastUpConv, bn: nn.BatchNorm2d) -> None:
        super().__init__()
        cout, cin = up.a.weight.shape[:2]
        w = torch.zeros(cout, 4, cin, 3, 3)
        w[:, 0] = up.a.weight  # (0, 0): rows i-1..i+1, columns j-1..j+1
        w[:, 1, :, :, 1:] = up.c.weight  # (0, 1): columns j..j+1
        w[:, 2, :, 1:, :] = up.b.weight  # (1, 0): rows i..i+1
        w[:, 3, :, 1:, 1:] = up.d.weight  # (1, 1)
        assert bn.running_var is not None and bn.running_mean is not None  # tracked: eval-mode statistics
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        self.conv = nn.Conv2d(cin, 4 * cout, 3, padding=1, bias=True)
        bias = (bn.bias - bn.running_mean * scale).repeat_interleave(4)
        with torch.no_grad():
            self.conv.weight.copy_((w * scale.view(cout, 1, 1, 1, 1)).reshape(4 * cout, cin, 3, 3))
            self.conv.bias.copy_(bias)  # type: ignore[union-attr]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.pixel_shuffle(self.conv(x), 2)


def int8_form(model: Fcrn) -> Fcrn:
    """A copy of ``model`` (eval mode) with every fast up-convolution and its batch norm as a
    :class:`ShuffleUpConv`: what is quantised. The naive form is quantised as it is."""
    out = copy.deepcopy(model).cpu().eval()
    for block in out.decoder:
        if isinstance(block, UpProjection):
            for up, bn in (("up1", "bn1"), ("up_skip", "bn_skip")):
                conv = getattr(block, up)
                if isinstance(conv, FastUpConv):
                    setattr(block, up, ShuffleUpConv(conv, getattr(block, bn)))
                    setattr(block, bn, nn.Identity())
    return out


def _mapping() -> Any:
    """The x86 default, with the heads (the maps the ranking fits) kept in fp32."""
    from torch.ao.quantization import get_default_qconfig_mapping

    return get_default_qconfig_mapping(BACKEND).set_module_name("heads", None)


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
    prepared = prepare_fx(int8_form(model), _mapping(), _example(model.config))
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
    graph = convert_fx(prepare_fx(int8_form(Fcrn(config)), _mapping(), _example(config)))
    graph.load_state_dict(state, strict=True)
    return graph.eval()
