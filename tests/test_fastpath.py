"""The fused inference engine computes the same function as the training modules."""

from __future__ import annotations

from typing import TypeVar

import pytest
import torch
import torchvision
from torch import nn

from graspbag.model.config import ModelConfig
from graspbag.model.fastpath import PackedConv2d, mkldnn_available, optimise_for_inference
from graspbag.model.inference import Engine, Predictor
from graspbag.model.network import Fcrn
from tests.helpers import bf16_kernels

PATHS = [False, True] if mkldnn_available() else [False]


M = TypeVar("M", bound=nn.Module)


def _trained_looking(model: M, seed: int = 0) -> M:
    """Batch-norm statistics and affine terms away from the identity, so folding them is tested."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            assert m.running_mean is not None and m.running_var is not None
            m.running_mean.copy_(torch.randn(m.num_features, generator=g) * 0.2)
            m.running_var.copy_(torch.rand(m.num_features, generator=g) * 1.5 + 0.5)
            m.weight.data.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(m.num_features, generator=g) * 0.1)
    if isinstance(model, Fcrn):
        nn.init.normal_(model.heads.weight, std=0.05, generator=g)
    return model.eval()


def _images(n: int, px: int, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 3, px, px, generator=g) * 255).contiguous(memory_format=torch.channels_last)


@pytest.mark.parametrize("use_mkldnn", PATHS)
@pytest.mark.parametrize(
    "config",
    [
        ModelConfig(backbone="resnet18", encoder_stages=3, hypotheses=3, input_px=64),
        ModelConfig(backbone="resnet50", encoder_stages=4, hypotheses=2, input_px=64),
        ModelConfig(
            backbone="resnet34", encoder_stages=3, hypotheses=2, input_px=64, fast_upprojection=False
        ),
        # MBConv blocks: ReLU6 and the residual add fused, TensorFlow's asymmetric pad kept
        ModelConfig(backbone="efficientnet_lite0", encoder_stages=3, hypotheses=3, input_px=64),
        ModelConfig(backbone="efficientnet_lite2", encoder_stages=4, hypotheses=2, input_px=64),
    ],
    ids=["resnet18-fast", "resnet50-fast", "resnet34-naive", "lite0-x3", "lite2-x4"],
)
def test_fused_fcrn_equals_the_eager_model_in_fp32(config: ModelConfig, use_mkldnn: bool) -> None:
    torch.manual_seed(0)
    model = _trained_looking(Fcrn(config))
    x = _images(2, config.input_px)
    with torch.inference_mode():
        expected = model(x).maps
        fused = optimise_for_inference(model, torch.float32, use_mkldnn=use_mkldnn)
        got = fused(x).maps
    assert got.dtype == torch.float32
    assert torch.allclose(got, expected, rtol=1e-4, atol=1e-4 * float(expected.abs().max()))
    # No batch norm, dropout or bare convolution survives the conversion.
    kinds = {type(m) for m in fused.modules()}
    assert nn.BatchNorm2d not in kinds and nn.Conv2d not in kinds


@pytest.mark.parametrize("use_mkldnn", PATHS)
def test_fused_torchvision_resnet_equals_eager(use_mkldnn: bool) -> None:
    torch.manual_seed(0)
    model = _trained_looking(torchvision.models.resnet18(weights=None))
    x = torch.randn(2, 3, 64, 64).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        expected = model(x)
        got = optimise_for_inference(model, torch.float32, use_mkldnn=use_mkldnn)(x)
    assert torch.allclose(got, expected, rtol=1e-4, atol=1e-4 * float(expected.abs().max()))


@bf16_kernels()
def test_fused_bf16_is_close_to_fp32() -> None:
    torch.manual_seed(0)
    config = ModelConfig(backbone="resnet18", encoder_stages=3, hypotheses=3, input_px=64)
    model = _trained_looking(Fcrn(config))
    x = _images(2, 64)
    with torch.inference_mode():
        expected = model(x).maps
        got = optimise_for_inference(model, torch.bfloat16)(x).maps
    assert got.dtype == torch.bfloat16
    assert float((got.float() - expected).abs().max()) < 0.03 * float(expected.abs().max())


@pytest.mark.parametrize("use_mkldnn", PATHS)
def test_packed_weights_serve_other_batch_sizes(use_mkldnn: bool) -> None:
    """The weight is laid out for the first input's size; later sizes (the last partial batch) still work."""
    torch.manual_seed(0)
    conv, bn = nn.Conv2d(8, 16, 3, padding=1), _trained_looking(nn.BatchNorm2d(16))
    packed = PackedConv2d.from_conv(conv, bn, torch.float32, relu=True, use_mkldnn=use_mkldnn)
    for n in (4, 1, 3):
        x = torch.randn(n, 8, 10, 12).contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            expected = torch.relu(bn(conv(x)))
            other = torch.randn_like(expected).contiguous(memory_format=torch.channels_last)
            assert torch.allclose(packed(x), expected, atol=1e-5)
            assert torch.allclose(packed(x, other), torch.relu(bn(conv(x)) + other), atol=1e-5)


def test_a_batch_norm_without_a_convolution_is_refused() -> None:
    with pytest.raises(ValueError, match="batch norm"):
        optimise_for_inference(nn.Sequential(nn.ReLU(), nn.BatchNorm2d(4)))


def test_predictor_engines_agree() -> None:
    torch.manual_seed(0)
    model = _trained_looking(
        Fcrn(ModelConfig(backbone="resnet18", encoder_stages=3, hypotheses=2, input_px=64))
    )
    pixels = torch.randint(0, 256, (3, 3, 64, 64), dtype=torch.uint8)
    maps = {
        engine: Predictor(model, torch.device("cpu"), "fp32", engine=engine).maps(pixels)
        for engine in (Engine.FUSED, Engine.EAGER)
    }
    scale = float(maps[Engine.EAGER].abs().max())
    assert torch.allclose(maps[Engine.FUSED], maps[Engine.EAGER], atol=1e-4 * scale)
    # The Predictor converts a copy: the training modules are left as they were.
    assert any(isinstance(m, nn.BatchNorm2d) for m in model.modules())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
@pytest.mark.parametrize("precision", ["fp16", "bf16"])
def test_fused_engine_on_cuda_matches_fp32(precision: str) -> None:
    torch.manual_seed(0)
    model = _trained_looking(
        Fcrn(ModelConfig(backbone="resnet18", encoder_stages=3, hypotheses=2, input_px=64))
    )
    pixels = torch.randint(0, 256, (4, 3, 64, 64), dtype=torch.uint8)
    reference = Predictor(model, torch.device("cpu"), "fp32", engine=Engine.EAGER).maps(pixels)
    got = Predictor(model, torch.device("cuda"), precision, engine=Engine.FUSED).maps(pixels).cpu()
    assert float((got - reference).abs().max()) < 0.03 * float(reference.abs().max())


@pytest.mark.parametrize("how", ["changed", "missing"])
def test_a_torch_whose_private_ops_changed_or_went_gets_the_public_path(
    how: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The torch pin's safety net: the oneDNN ops are probed once per process; made unusable (a call
    that no longer fits, or the op gone), the fused engine runs F.conv2d and still equals eager."""
    from graspbag.model import fastpath

    def changed(*args: object, **kwargs: object) -> None:
        raise TypeError("mkldnn_reorder_conv2d_weight(): incompatible function arguments")

    if how == "changed":
        monkeypatch.setattr(torch._C._nn, "mkldnn_reorder_conv2d_weight", changed)
    else:
        monkeypatch.delattr(torch._C._nn, "mkldnn_reorder_conv2d_weight")
    fastpath._mkldnn_probe.cache_clear()
    fastpath._relu6_probe.cache_clear()
    try:
        assert not fastpath.mkldnn_available()
        reason = fastpath._mkldnn_probe()
        assert reason is not None and ("TypeError" in reason if how == "changed" else "no oneDNN" in reason)
        torch.manual_seed(0)
        model = Fcrn(ModelConfig(backbone="resnet18", encoder_stages=3, hypotheses=2, input_px=64)).eval()
        x = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8).contiguous(
            memory_format=torch.channels_last
        )
        with torch.no_grad():
            want = model(x).maps
            fused = optimise_for_inference(model.to(memory_format=torch.channels_last), torch.float32)
            assert not any(getattr(m, "use_mkldnn", False) for m in fused.modules())
            torch.testing.assert_close(fused(x).maps, want, rtol=1e-4, atol=1e-4)
    finally:
        monkeypatch.undo()
        fastpath._mkldnn_probe.cache_clear()
        fastpath._relu6_probe.cache_clear()
