"""The network in the form it leaves torch in (ONNX, OpenVINO, int8): each fast up-convolution and its
batch norm as one convolution and a pixel shuffle, the belief maps as the one output, and that network
as an ONNX graph (:func:`onnx_bytes`: what ``export --onnx`` writes and ``--engine onnxruntime`` runs).

Why this form: torch's TorchScript-based exporters export the fast up-projection's strided interleave
wrongly (0.52 off on maps that peak at 0.53, measured on the demo model); and in int8 the four
sub-convolutions' outputs would carry four scales that the interleave cannot merge without
requantising, where one convolution to four times the channels shares one. The map is the same to
float rounding (tested), and one large convolution runs faster than four small ones.
"""

from __future__ import annotations

import copy
import tempfile
import warnings
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from graspbag.model.network import FastUpConv, Fcrn, UpProjection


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


def deploy_form(model: Fcrn) -> Fcrn:
    """A copy of ``model`` (eval mode) with every fast up-convolution and its batch norm as a
    :class:`ShuffleUpConv`: what is exported and quantised. The naive form is kept as it is."""
    out = copy.deepcopy(model).cpu().eval()
    for block in out.decoder:
        if isinstance(block, UpProjection):
            for up, bn in (("up1", "bn1"), ("up_skip", "bn_skip")):
                conv = getattr(block, up)
                if isinstance(conv, FastUpConv):
                    setattr(block, up, ShuffleUpConv(conv, getattr(block, bn)))
                    setattr(block, bn, nn.Identity())
    return out


class MapsOnly(nn.Module):
    """The network with one output, the belief maps: what an exported graph gives."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        maps: torch.Tensor = self.model(pixels).maps
        return maps


OPSET = 17


def onnx_bytes(model: Any, input_px: int, batch: int = 2) -> bytes:
    """An FCRN (eval mode, on the CPU) as an ONNX graph ``pixels`` -> ``maps``, dynamic in the batch."""
    import onnx

    net = MapsOnly(deploy_form(model)).eval()
    example = torch.randint(0, 256, (batch, 3, input_px, input_px), dtype=torch.uint8)
    with tempfile.TemporaryDirectory(prefix="graspbag-onnx-") as tmp, warnings.catch_warnings():
        # the exporter's note that it leaves a Slice of a step other than 1 unfolded (the Lite
        # encoders' TensorFlow "same" padding): the graph is correct, and three notes of it on a
        # user's first run with --engine auto say nothing they can act on
        warnings.filterwarnings("ignore", message="Constant folding - Only steps=1", category=UserWarning)
        raw = Path(tmp) / "model.onnx"
        torch.onnx.export(
            net,
            (example,),
            str(raw),
            input_names=["pixels"],
            output_names=["maps"],
            dynamic_axes={"pixels": {0: "batch"}, "maps": {0: "batch"}},
            opset_version=OPSET,
            dynamo=False,
        )
        data: bytes = onnx.load(str(raw)).SerializeToString()
    return data
