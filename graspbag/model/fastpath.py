"""The networks' inference form: batch norm folded, weights cast once, oneDNN kernels with fused post-ops.

:func:`optimise_for_inference` turns a trained :class:`~graspbag.model.network.Fcrn` (or a torchvision ResNet,
for the benchmark's baseline) into a module that computes the same function faster:

- every batch norm is folded into the convolution before it (eval mode: BN is an affine map);
- weights are cast to the compute dtype once (autocast casts them on every call: 64 M parameters per
  batch for the paper's model);
- on the CPU, weights are laid out once in oneDNN's blocked format (eager convolutions re-lay them out
  on every call) and ReLU and the residual add run as post-ops of the convolution that produces them;
- the fast up-projection's four sub-pixel convolutions read the input through the convolution's own
  symmetric padding and a cropped view instead of four padded copies, and write straight into the
  interleaved main and skip tensors.

The CPU kernels come from ``torch.ops.mkldnn`` — the ops ``torch.compile`` lowers convolutions to when
it freezes weights (``torch._inductor.fx_passes.mkldnn_fusion``). They are not a public API, so their
use is probed (:func:`mkldnn_available`: present, callable as this module calls them, and computing
``F.conv2d``'s result) and everything falls back to ``F.conv2d`` (on CUDA, or on a torch without them
or with them changed); both paths are tested equal to the plain model, and the fallback is tested by
making the op fail.

Contract: inference only (no autograd), on the device the module was on when it was converted; the input
and the activations are channels-last.
"""

from __future__ import annotations

import copy
import functools
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from graspbag.model.efficientnet import MBConv
from graspbag.model.network import FastUpConv, NaiveUpConv, UpProjection

_CL = torch.channels_last


def mkldnn_available() -> bool:
    """Whether the oneDNN convolution ops with packed weights and post-ops exist in this torch *and*
    compute what they computed when this code was written: one trial of each call this module makes
    (pack, convolution + ReLU, convolution + add + ReLU) on a tiny input against ``F.conv2d``, once per
    process. A torch that removed or changed them (they are not a public API) gets the public path."""
    return _mkldnn_probe() is None


@functools.cache
def _mkldnn_probe() -> str | None:
    """None when the private oneDNN ops work as expected; else what failed (the fallback's reason)."""
    ops = torch.ops.mkldnn
    if not torch.backends.mkldnn.is_available():  # type: ignore[no-untyped-call]
        return "this torch has no oneDNN"
    if not hasattr(ops, "_convolution_pointwise") or not hasattr(
        torch._C._nn, "mkldnn_reorder_conv2d_weight"
    ):
        return "this torch has no oneDNN convolutions with post-ops"
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(1, 4, 5, 5, generator=gen).contiguous(memory_format=_CL)
    other = torch.randn(1, 4, 5, 5, generator=gen).contiguous(memory_format=_CL)
    w = torch.randn(4, 4, 3, 3, generator=gen).contiguous(memory_format=_CL)
    b = torch.randn(4, generator=gen)
    want = F.conv2d(x, w, b, padding=1)
    try:
        packed = torch._C._nn.mkldnn_reorder_conv2d_weight(  # type: ignore[call-arg]
            w.contiguous().to_mkldnn(), [1, 1], [1, 1], [1, 1], 1, list(x.shape)
        )
        args = ([1, 1], [1, 1], [1, 1], 1)
        relu = ops._convolution_pointwise(x, packed, b, *args, "relu", [], None)
        added = ops._convolution_pointwise.binary(x, other, packed, b, *args, "add", 1.0, "relu", [], None)
    except (RuntimeError, TypeError, AttributeError) as err:
        return f"the oneDNN ops' calls failed ({type(err).__name__}: {str(err).splitlines()[0][:200] if str(err) else ''})"
    if not (
        torch.allclose(relu, want.relu(), atol=1e-4)
        and torch.allclose(added, (want + other).relu(), atol=1e-4)
    ):
        return "the oneDNN ops compute something else in this torch"
    return None


def relu6_kernels() -> bool:
    """Whether the oneDNN convolution computes ReLU6 (``hardtanh`` 0..6) as its post-op, checked like
    :func:`mkldnn_available`; without it a ReLU6 convolution runs the public path."""
    return mkldnn_available() and _relu6_probe()


@functools.cache
def _relu6_probe() -> bool:
    gen = torch.Generator().manual_seed(1)
    x = (4 * torch.randn(1, 4, 5, 5, generator=gen)).contiguous(memory_format=_CL)
    w = torch.randn(4, 4, 3, 3, generator=gen).contiguous(memory_format=_CL)
    b = torch.randn(4, generator=gen)
    try:
        packed = torch._C._nn.mkldnn_reorder_conv2d_weight(  # type: ignore[call-arg]
            w.contiguous().to_mkldnn(), [1, 1], [1, 1], [1, 1], 1, list(x.shape)
        )
        got = torch.ops.mkldnn._convolution_pointwise(
            x, packed, b, [1, 1], [1, 1], [1, 1], 1, "hardtanh", [0.0, 6.0], None
        )
    except (RuntimeError, TypeError, AttributeError):
        return False
    return bool(torch.allclose(got, F.conv2d(x, w, b, padding=1).clamp(0, 6), atol=1e-4))


def _fold(
    conv_weight: torch.Tensor, conv_bias: torch.Tensor | None, bn: nn.BatchNorm2d | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight and bias of ``bn(conv(x))`` as one convolution (float32)."""
    w = conv_weight.detach().float()
    b = torch.zeros(w.shape[0], device=w.device) if conv_bias is None else conv_bias.detach().float()
    if bn is None:
        return w, b
    if bn.running_mean is None or bn.running_var is None:
        raise ValueError(f"a batch norm without running statistics cannot be folded: {bn}")
    scale = bn.running_var.float().add(bn.eps).rsqrt()
    if bn.weight is not None:
        scale = scale * bn.weight.detach().float()
    shift = bn.bias.detach().float() if bn.bias is not None else torch.zeros_like(scale)
    return w * scale.view(-1, 1, 1, 1), (b - bn.running_mean.float()) * scale + shift


class PackedConv2d(nn.Module):
    """``act(conv(x) + bias [+ other])`` with the weight cast (and, on the CPU, laid out) once; ``act``
    is ReLU (``relu``), ReLU6 (``relu6``, without the residual add) or none."""

    def __init__(
        self,
        weight: torch.Tensor,
        bias: torch.Tensor,
        *,
        dtype: torch.dtype,
        padding: tuple[int, int] = (0, 0),
        stride: tuple[int, int] = (1, 1),
        dilation: tuple[int, int] = (1, 1),
        groups: int = 1,
        relu: bool = False,
        use_mkldnn: bool | None = None,
        relu6: bool = False,
    ) -> None:
        super().__init__()
        self.weight: torch.Tensor
        self.bias: torch.Tensor
        self.register_buffer("weight", weight.to(dtype).contiguous(memory_format=_CL))
        self.register_buffer("bias", bias.to(dtype))
        on_cpu = weight.device.type == "cpu"
        self.use_mkldnn = (mkldnn_available() and on_cpu) if use_mkldnn is None else use_mkldnn
        if relu6 and self.use_mkldnn and not relu6_kernels():
            self.use_mkldnn = False
        self.relu6 = relu6
        self.dtype = dtype
        self.padding = list(padding)
        self.stride = list(stride)
        self.dilation = list(dilation)
        self.groups = groups
        self.relu = relu
        self._packed: Any = None  # the oneDNN weight, laid out for the first input's size

    @classmethod
    def from_conv(
        cls,
        conv: nn.Conv2d,
        bn: nn.BatchNorm2d | None,
        dtype: torch.dtype,
        relu: bool = False,
        use_mkldnn: bool | None = None,
        relu6: bool = False,
    ) -> PackedConv2d:
        if conv.padding_mode != "zeros" or isinstance(conv.padding, str):
            raise ValueError(f"only explicit zero padding is supported, got {conv}")
        w, b = _fold(conv.weight, conv.bias, bn)
        return cls(
            w,
            b,
            dtype=dtype,
            padding=conv.padding,  # type: ignore[arg-type]
            stride=conv.stride,  # type: ignore[arg-type]
            dilation=conv.dilation,  # type: ignore[arg-type]
            groups=conv.groups,
            relu=relu,
            use_mkldnn=use_mkldnn,
            relu6=relu6,
        )

    def _pack(self, x: torch.Tensor) -> Any:
        if self._packed is None:
            self._packed = torch._C._nn.mkldnn_reorder_conv2d_weight(  # type: ignore[call-arg]
                self.weight.contiguous().to_mkldnn(),
                self.padding,
                self.stride,
                self.dilation,
                self.groups,
                list(x.shape),
            )
        return self._packed

    def forward(self, x: torch.Tensor, other: torch.Tensor | None = None) -> torch.Tensor:
        x = x.to(self.dtype).contiguous(memory_format=_CL)
        if self.use_mkldnn:
            ops = torch.ops.mkldnn
            w = self._pack(x)
            args = (self.padding, self.stride, self.dilation, self.groups)
            if other is None:
                act, scalars = (
                    ("hardtanh", [0.0, 6.0]) if self.relu6 else ("relu" if self.relu else "none", [])
                )
                y: torch.Tensor = ops._convolution_pointwise(x, w, self.bias, *args, act, scalars, None)
                return y
            other = other.to(self.dtype).contiguous(memory_format=_CL)
            z: torch.Tensor = ops._convolution_pointwise.binary(
                x, other, w, self.bias, *args, "add", 1.0, "relu" if self.relu else None, [], None
            )
            return z.clamp_(0.0, 6.0) if self.relu6 else z  # no ReLU6 after an add in the fused op
        y = F.conv2d(x, self.weight, self.bias, self.stride, self.padding, self.dilation, self.groups)
        if other is not None:
            y = y.add_(other)
        if self.relu6:
            return y.clamp_(0.0, 6.0)
        return y.relu_() if self.relu else y


class PackedUpProjection(nn.Module):
    """:class:`~graspbag.model.network.UpProjection` in the fast form, folded: eight sub-pixel convolutions
    (main with ReLU, skip), interleaved once, then ``relu(conv2(main) + skip)`` in one kernel."""

    # Sub-pixel (row parity, column parity) of each sub-kernel; with the convolution's symmetric padding
    # of 1 a 2-tap direction starts one output row/column late, hence the crop of the same offset.
    _PARITY: ClassVar[dict[str, tuple[int, int]]] = {"a": (0, 0), "b": (1, 0), "c": (0, 1), "d": (1, 1)}

    def __init__(self, block: UpProjection, dtype: torch.dtype, use_mkldnn: bool | None = None) -> None:
        super().__init__()
        if not isinstance(block.up1, FastUpConv) or not isinstance(block.up_skip, FastUpConv):
            raise TypeError("PackedUpProjection takes the fast form; use PackedNaiveUpProjection")
        self.channels = block.bn1.num_features
        self.dtype = dtype

        def sub(up: FastUpConv, bn: nn.BatchNorm2d, relu: bool) -> nn.ModuleList:
            convs = []
            for k in self._PARITY:
                w, b = _fold(getattr(up, k).weight, getattr(up, k).bias, bn)
                convs.append(
                    PackedConv2d(w, b, dtype=dtype, padding=(1, 1), relu=relu, use_mkldnn=use_mkldnn)
                )
            return nn.ModuleList(convs)

        self.main = sub(block.up1, block.bn1, relu=True)
        self.skip = sub(block.up_skip, block.bn_skip, relu=False)
        self.conv2 = PackedConv2d.from_conv(block.conv2, block.bn2, dtype, relu=True, use_mkldnn=use_mkldnn)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, _c, h, w = x.shape
        c = self.channels
        main = torch.empty(n, h, 2, w, 2, c, dtype=self.dtype, device=x.device)
        skip = torch.empty_like(main)
        for (r, s), conv_main, conv_skip in zip(self._PARITY.values(), self.main, self.skip, strict=True):
            main[:, :, r, :, s] = conv_main(x)[:, :, r : r + h, s : s + w].permute(0, 2, 3, 1)
            skip[:, :, r, :, s] = conv_skip(x)[:, :, r : r + h, s : s + w].permute(0, 2, 3, 1)
        main_nchw = main.view(n, 2 * h, 2 * w, c).permute(0, 3, 1, 2)
        skip_nchw = skip.view(n, 2 * h, 2 * w, c).permute(0, 3, 1, 2)
        y: torch.Tensor = self.conv2(main_nchw, skip_nchw)
        return y


class PackedNaiveUpProjection(nn.Module):
    """The naive (unpool + 5x5) up-projection, folded and packed the same way: the benchmark's fair
    reference for :class:`PackedUpProjection`."""

    def __init__(self, block: UpProjection, dtype: torch.dtype, use_mkldnn: bool | None = None) -> None:
        super().__init__()
        if not isinstance(block.up1, NaiveUpConv) or not isinstance(block.up_skip, NaiveUpConv):
            raise TypeError("PackedNaiveUpProjection takes the naive form")
        self.dtype = dtype
        self.up1 = PackedConv2d.from_conv(block.up1.conv, block.bn1, dtype, relu=True, use_mkldnn=use_mkldnn)
        self.up_skip = PackedConv2d.from_conv(block.up_skip.conv, block.bn_skip, dtype, use_mkldnn=use_mkldnn)
        self.conv2 = PackedConv2d.from_conv(block.conv2, block.bn2, dtype, relu=True, use_mkldnn=use_mkldnn)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, c, h, w = x.shape
        up = torch.zeros(n, h, 2, w, 2, c, dtype=self.dtype, device=x.device)
        up[:, :, 0, :, 0] = x.permute(0, 2, 3, 1)
        u = up.view(n, 2 * h, 2 * w, c).permute(0, 3, 1, 2)
        y: torch.Tensor = self.conv2(self.up1(u), self.up_skip(u))
        return y


class PackedResidual(nn.Module):
    """A torchvision ``BasicBlock`` or ``Bottleneck``: ReLUs and the residual add fused into the convs."""

    def __init__(self, block: nn.Module, dtype: torch.dtype, use_mkldnn: bool | None = None) -> None:
        super().__init__()
        names = ["conv1", "conv2", "conv3"] if hasattr(block, "conv3") else ["conv1", "conv2"]
        self.convs = nn.ModuleList(
            PackedConv2d.from_conv(
                getattr(block, name), getattr(block, f"bn{name[-1]}"), dtype, relu=True, use_mkldnn=use_mkldnn
            )
            for name in names
        )
        down: nn.Sequential | None = block.downsample  # type: ignore[assignment]
        self.downsample = (
            None if down is None else PackedConv2d.from_conv(down[0], down[1], dtype, use_mkldnn=use_mkldnn)  # type: ignore[arg-type]
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = x
        for conv in self.convs[:-1]:
            out = conv(out)
        y: torch.Tensor = self.convs[-1](out, identity)
        return y


class PackedMBConv(nn.Module):
    """An EfficientNet-Lite block: [expand] → depthwise → project, ReLU6s and the residual add fused into
    the convolutions that produce them (TensorFlow's asymmetric padding stays a zero pad before them)."""

    def __init__(self, block: MBConv, dtype: torch.dtype, use_mkldnn: bool | None = None) -> None:
        super().__init__()
        self.expand = None if block.expand is None else _fold_sequential(block.expand, dtype, use_mkldnn)
        self.depthwise = _fold_sequential(block.depthwise, dtype, use_mkldnn)
        [project] = _fold_sequential(block.project, dtype, use_mkldnn)
        self.project: PackedConv2d = project  # type: ignore[assignment]
        self.residual = block.residual

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = x if self.expand is None else self.expand(x)
        out: torch.Tensor = self.project(self.depthwise(y), x if self.residual else None)
        return out


def _fold_sequential(seq: nn.Sequential, dtype: torch.dtype, use_mkldnn: bool | None) -> nn.Sequential:
    """Conv2d [+ BatchNorm2d] [+ ReLU] runs become one PackedConv2d; other children are converted."""
    children = list(seq.children())
    out: list[nn.Module] = []
    i = 0
    while i < len(children):
        child = children[i]
        if isinstance(child, nn.Conv2d):
            bn = children[i + 1] if i + 1 < len(children) else None
            bn = bn if isinstance(bn, nn.BatchNorm2d) else None
            j = i + 1 + (bn is not None)
            relu = j < len(children) and isinstance(children[j], nn.ReLU)
            relu6 = j < len(children) and isinstance(children[j], nn.ReLU6)
            out.append(
                PackedConv2d.from_conv(child, bn, dtype, relu=relu, use_mkldnn=use_mkldnn, relu6=relu6)
            )
            i = j + (relu or relu6)
        else:
            out.append(_convert(child, dtype, use_mkldnn))
            i += 1
    return nn.Sequential(*out)


def _convert(module: nn.Module, dtype: torch.dtype, use_mkldnn: bool | None) -> nn.Module:
    from torchvision.models.resnet import BasicBlock, Bottleneck, ResNet

    if isinstance(module, UpProjection):
        if isinstance(module.up1, FastUpConv):
            return PackedUpProjection(module, dtype, use_mkldnn)
        return PackedNaiveUpProjection(module, dtype, use_mkldnn)
    if isinstance(module, BasicBlock | Bottleneck):
        return PackedResidual(module, dtype, use_mkldnn)
    if isinstance(module, MBConv):
        return PackedMBConv(module, dtype, use_mkldnn)
    if isinstance(module, nn.Sequential):
        return _fold_sequential(module, dtype, use_mkldnn)
    if isinstance(module, nn.Conv2d):
        return PackedConv2d.from_conv(module, None, dtype, use_mkldnn=use_mkldnn)
    if isinstance(module, nn.Linear):
        return module.to(dtype)
    if isinstance(module, nn.BatchNorm2d):
        raise ValueError(f"a batch norm with no convolution before it cannot be folded: {module}")
    if isinstance(module, ResNet):  # the stem is three attributes, not a Sequential
        module.conv1 = PackedConv2d.from_conv(module.conv1, module.bn1, dtype, True, use_mkldnn)
        module.bn1 = nn.Identity()
        module.relu = nn.Identity()
    for name, child in list(module.named_children()):
        if not isinstance(child, nn.Identity):
            setattr(module, name, _convert(child, dtype, use_mkldnn))
    return module


def optimise_for_inference(
    module: nn.Module, dtype: torch.dtype = torch.float32, use_mkldnn: bool | None = None
) -> nn.Module:
    """A converted copy of ``module`` (an Fcrn, a torchvision ResNet or parts of them) for inference in
    ``dtype``; ``use_mkldnn=None`` picks the oneDNN kernels on the CPU when this torch has them."""
    with torch.no_grad():
        converted = _convert(copy.deepcopy(module).eval(), dtype, use_mkldnn)
    return converted.eval().requires_grad_(False)
