"""Which precisions this machine computes: decided from the hardware, and both branches on every CPU."""

from __future__ import annotations

import pytest
import torch

from graspbag.model import precision
from graspbag.model.config import ModelConfig, Precision
from graspbag.model.fastpath import PackedConv2d, mkldnn_available
from graspbag.model.inference import Predictor
from graspbag.model.network import Fcrn
from graspbag.model.precision import PrecisionUnavailable

CPU = torch.device("cpu")


@pytest.mark.skipif(not mkldnn_available(), reason="this torch has no oneDNN convolution ops")
def test_bf16_detection_agrees_with_the_kernels() -> None:
    """The detection's answer is what the fused engine's own bf16 convolution then does on this CPU:
    it runs where bf16 is reported, and oneDNN refuses it where it is not."""
    conv = torch.nn.Conv2d(8, 16, 3, padding=1)
    packed = PackedConv2d.from_conv(conv, None, torch.bfloat16, use_mkldnn=True)
    x = torch.randn(1, 8, 12, 12).contiguous(memory_format=torch.channels_last)
    if precision.cpu_bf16().ok:
        with torch.inference_mode():
            y = packed(x)
        assert y.dtype == torch.bfloat16
        assert torch.allclose(y.float(), conv(x), atol=0.05 * float(conv(x).abs().max()))
    else:
        with pytest.raises(RuntimeError, match="bf16"), torch.inference_mode():
            packed(x)


INT8_HERE = (Precision.INT8,) if precision.cpu_int8().ok else ()  #: x86 CPUs with AVX2


def test_the_reason_names_the_cpu_and_its_capability() -> None:
    found = precision.cpu_bf16()
    assert precision.cpu_model() in found.reason
    assert f"torch CPU capability {torch.backends.cpu.get_cpu_capability()}" in found.reason


def test_without_bf16_the_default_is_fp32_and_bf16_is_refused(no_bf16: str) -> None:
    assert precision.default_precision(CPU) is Precision.FP32
    assert precision.available(CPU) == (Precision.FP32, *INT8_HERE)
    with pytest.raises(PrecisionUnavailable, match=r"--precision bf16 is not available on cpu: .*has: fp32"):
        precision.check(CPU, "bf16")
    model = Fcrn(ModelConfig(backbone="resnet18", encoder_stages=3, hypotheses=2, input_px=64))
    with pytest.raises(PrecisionUnavailable, match="AVX2"):
        Predictor(model, CPU, "bf16")
    with pytest.raises(PrecisionUnavailable):
        precision.autocast(CPU, "bf16")


def test_with_native_bf16_it_is_the_default(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(precision, "cpu_bf16", lambda: precision.Support(True, "test: native"))
    monkeypatch.setattr(precision, "native_bf16", lambda: True)
    assert precision.default_precision(CPU) is Precision.BF16
    assert precision.available(CPU) == (Precision.FP32, Precision.BF16, *INT8_HERE)


def test_emulated_bf16_runs_when_asked_but_is_not_the_default(monkeypatch: pytest.MonkeyPatch) -> None:
    """AVX-512 without BF16: oneDNN packs bf16 (slower than fp32), so fp32 stays the default."""
    monkeypatch.setattr(precision, "cpu_bf16", lambda: precision.Support(True, "test: emulated"))
    monkeypatch.setattr(precision, "native_bf16", lambda: False)
    assert precision.default_precision(CPU) is Precision.FP32
    assert precision.check(CPU, "bf16") is Precision.BF16


def test_fp16_is_for_cuda_only() -> None:
    with pytest.raises(PrecisionUnavailable, match="fp16 autocast is for CUDA"):
        precision.check(CPU, "fp16")
    assert precision.support(torch.device("cuda"), "fp16").ok
    assert precision.default_precision(torch.device("cuda")) is Precision.FP16


def test_the_run_of_auto_precision_uses_fp32_without_bf16(no_bf16: str, tmp_path) -> None:
    from click.testing import CliRunner
    from graspbag.cli.main import cli

    from graspbag.datasets.fixtures import shipped_fixture

    out, summary = tmp_path / "out.mcap", tmp_path / "s.json"
    args = [str(shipped_fixture()), "-o", str(out), "--summary-json", str(summary), "--device", "cpu"]
    result = CliRunner().invoke(cli, ["run", *args])
    assert result.exit_code == 0, result.output
    assert "(fp32)" in result.output
    import json

    assert json.loads(summary.read_text())["precision"] == "fp32"


def test_without_int8_kernels_int8_is_refused_and_skipped(monkeypatch: pytest.MonkeyPatch) -> None:
    """A CPU without torch's x86 int8 engine (whatever this one has): int8 is a usage error naming why
    before any model loads, and the benches report it as skipped."""
    import json

    from click.testing import CliRunner
    from graspbag.cli.main import cli

    reason = "int8 needs torch's x86 quantized engine (this machine has: qnnpack)"
    monkeypatch.setattr(precision, "cpu_int8", lambda: precision.Support(False, reason))
    assert Precision.INT8 not in precision.available(CPU)
    with pytest.raises(PrecisionUnavailable, match="--precision int8 is not available on cpu: int8 needs"):
        precision.check(CPU, "int8")
    result = CliRunner().invoke(
        cli, ["run", "--precision", "int8", "--device", "cpu", "-o", "/nonexistent/o.mcap"]
    )
    assert result.exit_code == 2 and reason in result.output
    bench = CliRunner().invoke(
        cli, ["bench", "model", "--precision", "int8", "--device", "cpu", "--json", "--repeats", "1"]
    )
    assert bench.exit_code == 0, bench.output
    r = json.loads(bench.output.strip().splitlines()[-1])
    assert r["measured"] == [] and r["skipped"] == {"int8": reason}
