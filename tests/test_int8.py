"""int8: a checkpoint exported with a network quantised on named images (NNCF, stored as OpenVINO IR), run
with --precision int8 by run, evaluate and the benches (in OpenVINO); its maps near the float network's;
refused clearly where it cannot run; an old FX int8 checkpoint refused with the reason."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from graspbag.model import precision
from graspbag.model.checkpoint import load_checkpoint
from graspbag.model.config import Precision
from tests.helpers import FIXTURES, graspbag_run, invoke, viewer

pytestmark = pytest.mark.skipif(
    not precision.cpu_int8().ok, reason=f"needs int8: {precision.cpu_int8().reason}"
)


@pytest.fixture(scope="module")
def int8_model(tiny_model: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("int8") / "tiny-int8.pt"
    result = invoke(
        "export", tiny_model, "-o", out, "--int8", "--calibrate", FIXTURES / "foxglove_protobuf.mcap",
        "--calibration-images", "6",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    return out


def test_the_export_stores_the_int8_network_and_its_calibration(int8_model: Path, tiny_model: Path) -> None:
    ckpt = load_checkpoint(int8_model)
    assert ckpt.int8_openvino is not None and ckpt.training_state is None
    cal = ckpt.provenance["int8"]
    assert cal["calibration"].endswith("foxglove_protobuf.mcap") and cal["calibration_images"] == 6
    assert "NNCF" in cal["flow"] and cal["openvino"] and cal["nncf"]
    # measured at export, against the float network on the calibration images: what --engine auto asks
    assert 0.0 <= cal["agreement"] <= 1.0 and "6 calibration images" in cal["agreement_on"]
    from graspbag.model.autoengine import MIN_INT8_AGREEMENT, candidates
    from graspbag.model.inference import Engine

    found, skipped = candidates(ckpt, torch.device("cpu"), None)
    assert ((Engine.OPENVINO, Precision.INT8) in found) is (cal["agreement"] >= MIN_INT8_AGREEMENT), skipped
    assert ckpt.provenance["exported_from_sha256"] == load_checkpoint(tiny_model).sha256
    # The loaded int8 network computes the float network's maps to within the quantisation's error.
    torch.manual_seed(0)
    x = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8)
    with torch.no_grad():
        q = ckpt.build_for(Precision.INT8)(x)
        f = ckpt.build()(x).maps
    assert q.dtype == torch.float32 and q.shape == f.shape
    assert float((q - f).abs().max()) < 0.25 * float(f.abs().max()) + 1e-3


def test_run_and_evaluate_at_int8(int8_model: Path, tmp_path: Path) -> None:
    result, summary = graspbag_run(
        FIXTURES / "ros1.bag", tmp_path / "o.mcap", int8_model, "--precision", "int8"
    )
    assert result.exit_code == 0, result.output
    assert summary["frames_ok"] == summary["frames_in"] > 0
    from graspbag.io.outputs import run_metadata

    assert run_metadata(tmp_path / "o.mcap")["graspbag.run"]["precision"] == "int8"
    [seen] = viewer(tmp_path / "o.mcap")  # every channel decodes as the viewer decodes it
    assert seen["undecodable"] == 0 and seen["unpaired"] == 0, seen
    evaluated = invoke("synth", tmp_path / "data", "--objects-per-class", "1", "--views", "1")
    assert evaluated.exit_code == 0, evaluated.output
    report = tmp_path / "eval.json"
    ev = invoke(
        "evaluate", tmp_path / "data", "--model", int8_model, "--precision", "int8", "--whole",
        "--json", report, "--device", "cpu",
    )  # fmt: skip
    assert ev.exit_code == 0, ev.output
    assert json.loads(report.read_text())["folds"][0]["images"] > 0


def test_int8_without_an_int8_network_or_calibration_is_refused(tiny_model: Path, tmp_path: Path) -> None:
    result, _ = graspbag_run(FIXTURES / "ros1.bag", tmp_path / "o.mcap", tiny_model, "--precision", "int8")
    assert result.exit_code != 0 and "has no int8 network" in result.output
    assert "graspbag export CKPT" in result.output and not (tmp_path / "o.mcap").exists()
    no_data = invoke("export", tiny_model, "-o", tmp_path / "x.pt", "--int8")
    assert no_data.exit_code == 2 and "--int8 needs --calibrate" in no_data.output
    missing = invoke("export", tiny_model, "-o", tmp_path / "x.pt", "--int8", "--calibrate", tmp_path)
    assert missing.exit_code != 0 and not (tmp_path / "x.pt").exists()


def test_int8_is_for_the_cpu() -> None:
    found = precision.support(torch.device("cuda"), "int8")
    assert not found.ok and "on CUDA use fp16" in found.reason


def test_bench_model_times_every_precision_in_one_run() -> None:
    result = invoke(
        "bench", "model", "--precision", "all", "--hypotheses", "2", "--input-px", "64", "--batch-size", "1",
        "--repeats", "1", "--warmup", "0", "--device", "cpu", "--json",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    r = json.loads(result.output.strip().splitlines()[-1])
    assert r["measured"][0] == "fp32" and "int8" in r["measured"]
    assert set(r["fcrn_ms_per_frame_by_precision"]) == set(r["measured"])
    assert r["speedup_over_first"]["fp32"] == 1.0


def test_an_int8_checkpoint_of_the_retired_fx_flow_is_refused_with_the_reason(
    tiny_model: Path, tmp_path: Path
) -> None:
    payload = torch.load(tiny_model, weights_only=True)
    payload["int8_state_dict"] = {"quantised.weight": torch.zeros(1)}  # what the FX flow stored
    old = tmp_path / "fx-int8.pt"
    torch.save(payload, old)
    ckpt = load_checkpoint(old)
    assert ckpt.int8_retired and ckpt.int8_openvino is None
    result, _ = graspbag_run(FIXTURES / "ros1.bag", tmp_path / "o.mcap", old, "--precision", "int8")
    assert (
        result.exit_code != 0 and "torch's FX flow" in result.output and "--int8 --calibrate" in result.output
    )
    assert not (tmp_path / "o.mcap").exists()
    fp32, _ = graspbag_run(FIXTURES / "ros1.bag", tmp_path / "f.mcap", old, "--precision", "fp32")
    assert fp32.exit_code == 0, fp32.output  # its float network still runs


def test_the_quantised_form_is_the_same_network_in_fp32() -> None:
    """Each fast up-convolution and its batch norm as one 3x3 convolution and a pixel shuffle: the same
    maps (batch norms with their own statistics, so the folding is exercised)."""
    from graspbag.model.config import ModelConfig
    from graspbag.model.deployform import ShuffleUpConv, deploy_form
    from graspbag.model.network import Fcrn

    torch.manual_seed(1)
    model = Fcrn(ModelConfig(backbone="resnet18", encoder_stages=3, hypotheses=3, input_px=64)).eval()
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            assert m.running_mean is not None and m.running_var is not None
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    shuffled = deploy_form(model)
    assert sum(isinstance(m, ShuffleUpConv) for m in shuffled.modules()) == 2 * len(model.decoder)
    x = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8)
    with torch.no_grad():
        torch.testing.assert_close(shuffled(x).maps, model(x).maps, rtol=1e-4, atol=1e-5)


def test_int8_is_not_a_training_precision() -> None:
    from graspbag.errors import ConfigError
    from graspbag.model.config import TrainConfig

    with pytest.raises(ConfigError, match="int8 is for inference"):
        TrainConfig(precision=Precision.INT8)


def test_an_int8_network_beside_the_checkpoint_is_found_and_only_for_it(
    tiny_model: Path, tmp_path: Path
) -> None:
    """export --int8 --beside writes CKPT.int8 and leaves CKPT's bytes alone; loading CKPT finds it and
    runs it at int8 (the way the shipped models carry theirs); beside another checkpoint it is ignored,
    and the provenance says why."""
    import shutil

    from graspbag.model.checkpoint import int8_beside, save_checkpoint
    from graspbag.model.config import ModelConfig
    from graspbag.model.network import Fcrn

    ckpt_path = tmp_path / "m.pt"
    shutil.copy(tiny_model, ckpt_path)
    before = load_checkpoint(ckpt_path).sha256
    result = invoke(
        "export", ckpt_path, "--int8", "--beside", "--calibrate", FIXTURES / "foxglove_protobuf.mcap",
        "--calibration-images", "6",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert int8_beside(ckpt_path) == tmp_path / "m.int8" and (tmp_path / "m.int8").is_file()
    ckpt = load_checkpoint(ckpt_path)
    assert ckpt.sha256 == before and ckpt.int8_openvino is not None
    assert ckpt.provenance["int8"]["file"] == "m.int8" and ckpt.provenance["int8"]["calibration_images"] == 6
    run, summary = graspbag_run(FIXTURES / "ros1.bag", tmp_path / "o.mcap", ckpt_path, "--precision", "int8")
    assert run.exit_code == 0 and summary["frames_ok"] == summary["frames_in"] > 0, run.output
    again = invoke("export", ckpt_path, "--int8", "--beside", "--calibrate", FIXTURES / "ros1.bag")
    assert again.exit_code == 1 and "already exists" in again.output
    # a copy (new inference, say) keeps the network beside it, bound to the copy, not inside it
    copied = invoke("export", ckpt_path, "-o", tmp_path / "c.pt", "--tta", "2")
    assert copied.exit_code == 0 and "c.int8" in copied.output, copied.output
    copy = load_checkpoint(tmp_path / "c.pt")
    assert "int8_openvino" not in torch.load(tmp_path / "c.pt", weights_only=True)
    assert copy.int8_openvino == ckpt.int8_openvino and copy.provenance["int8"]["file"] == "c.int8"
    assert (
        copy.trained_with.tta == 2
        and copy.provenance["int8"]["agreement"] == ckpt.provenance["int8"]["agreement"]
    )
    # a copy of weights stored in fp16 stays fp16 (fp32 would double it and add nothing)
    assert invoke("export", ckpt_path, "-o", tmp_path / "h.pt", "--half").exit_code == 0
    assert invoke("export", tmp_path / "h.pt", "-o", tmp_path / "h2.pt", "--tta", "2").exit_code == 0
    stored = torch.load(tmp_path / "h2.pt", weights_only=True)["state_dict"]
    assert {v.dtype for v in stored.values() if v.is_floating_point()} == {torch.float16}
    (tmp_path / "d.int8").write_bytes(b"")  # a file the copy's network would overwrite
    refused = invoke("export", ckpt_path, "-o", tmp_path / "d.pt")
    assert refused.exit_code == 1 and "d.int8" in refused.output and not (tmp_path / "d.pt").exists()
    # another checkpoint under the name the int8 file was made beside (retrained, say)
    save_checkpoint(
        ckpt_path, Fcrn(ModelConfig(backbone="resnet18", encoder_stages=3, hypotheses=3, input_px=64)), {}
    )
    moved = load_checkpoint(ckpt_path)
    assert (
        moved.int8_openvino is None
        and "made for another checkpoint" in moved.provenance["int8_beside_ignored"]
    )
    assert invoke("export", ckpt_path, "-o", tmp_path / "x.pt", "--beside").exit_code == 2


@pytest.mark.parametrize("backbone, stem", [("resnet18", 1), ("efficientnet_lite0", 4)])
def test_the_stem_and_the_heads_stay_fp32_and_every_image_calibrates(
    backbone: str, stem: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The int8 network quantises every convolution's input but the stem's (the encoder's convolutions
    at half the input's size: a ResNet's 7x7, a Lite's stem and first block) and the heads'; NNCF is
    asked for enough items that its full bias correction (a fifth of them) sees every batch."""
    nncf = pytest.importorskip("nncf")
    from graspbag.model import openvino_engine
    from graspbag.model.config import ModelConfig
    from graspbag.model.network import Fcrn

    torch.manual_seed(0)
    model = Fcrn(ModelConfig(backbone=backbone, encoder_stages=3, hypotheses=3, input_px=64)).eval()
    batches = [torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8) for _ in range(3)]
    asked: dict[str, int] = {}
    quantize = nncf.quantize

    def recording(*args: object, **kwargs: object) -> object:
        asked["subset_size"] = int(kwargs["subset_size"])  # type: ignore[call-overload]
        return quantize(*args, **kwargs)

    monkeypatch.setattr(nncf, "quantize", recording)
    quantised, images = openvino_engine.quantise(model, 64, batches)
    assert images == 6 and asked["subset_size"] // 5 >= len(batches)
    convs = [op for op in quantised.get_ordered_ops() if op.get_type_name().endswith("Convolution")]

    def quantised_input(op: object) -> bool:
        node = op.input_value(0).get_node()  # type: ignore[attr-defined]
        while node.get_type_name() == "MaxPool":  # NNCF quantises before it (a ResNet's stem pool)
            node = node.input_value(0).get_node()
        return bool(node.get_type_name() == "FakeQuantize")

    from_fq = [quantised_input(op) for op in convs]
    heads = ["heads" in op.get_friendly_name() for op in convs]
    assert heads[-1] and not from_fq[-1]
    assert from_fq[:stem] == [False] * stem and all(from_fq[stem:-1]), from_fq


def test_converting_with_nncf_imported_logs_nothing_of_cuda(tmp_path: Path) -> None:
    """OpenVINO's converter imports ``nncf.torch`` where NNCF is imported (``export --int8``), which
    imports ``torch.utils.cpp_extension``, which logged "No CUDA runtime is found" on every machine with
    a CUDA_HOME and no GPU: a line on the terminal of every int8 export. A fresh process, so that the
    import happens inside the conversion, with a CUDA_HOME of its own, so that it would log here too."""
    import os
    import subprocess
    import sys

    pytest.importorskip("nncf")
    if torch.cuda.is_available():
        pytest.skip("a machine with a GPU: torch logs nothing of a missing CUDA runtime")
    script = (
        "import nncf\n"
        "from graspbag.model.config import ModelConfig\n"
        "from graspbag.model.network import Fcrn\n"
        "from graspbag.model.openvino_engine import convert\n"
        "convert(Fcrn(ModelConfig(backbone='resnet18', encoder_stages=3, input_px=64)).eval(), 64)\n"
        "print('converted')\n"
    )
    env = {**os.environ, "CUDA_HOME": str(tmp_path)}
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300, env=env
    )
    assert done.returncode == 0 and "converted" in done.stdout, done.stderr
    assert "CUDA" not in done.stderr, done.stderr
