"""``graspbag export CKPT --onnx``: the network outside graspbag, uint8 pixels in and belief maps out,
a dynamic batch, the provenance in the metadata, the same maps as torch (onnxruntime)."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import invoke


def _onnx() -> None:
    if os.environ.get("CI"):  # CI installs the extra: a missing package is a failure there
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    else:
        pytest.importorskip("onnx", reason="the onnx extra: pip install -e '.[onnx]'")
        pytest.importorskip("onnxruntime", reason="the onnx extra: pip install -e '.[onnx]'")


def test_the_export_gives_torchs_maps_for_any_batch(tmp_path: Path, tiny_model: Path) -> None:
    _onnx()
    import onnx
    import onnxruntime as ort
    import torch

    from graspbag.model.checkpoint import load_checkpoint

    out = tmp_path / "tiny.onnx"
    result = invoke("export", tiny_model, "--onnx", "-o", out)
    assert result.exit_code == 0, result.output
    assert "max difference to torch" in result.output
    graph = onnx.load(str(out))
    meta = {p.key: p.value for p in graph.metadata_props}
    ckpt = load_checkpoint(tiny_model)
    assert meta["checkpoint_sha256"] == ckpt.sha256
    assert json.loads(meta["model_config"]) == ckpt.config.as_dict()
    assert json.loads(meta["preprocess"])["input_px"] == ckpt.config.input_px
    assert json.loads(meta["inference"]) == {"tta": 1}
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    [inp], [outp] = session.get_inputs(), session.get_outputs()
    assert (inp.name, inp.type, outp.name) == ("pixels", "tensor(uint8)", "maps")
    model = ckpt.build().eval()
    s = ckpt.config.input_px
    for n in (1, 5):
        pixels = torch.randint(0, 256, (n, 3, s, s), dtype=torch.uint8)
        got = session.run(["maps"], {"pixels": pixels.numpy()})[0]
        with torch.no_grad():
            want = model(pixels).maps.numpy()  # the training modules themselves, fast up-projection
        assert got.shape == (n, ckpt.config.hypotheses, ckpt.config.map_px, ckpt.config.map_px)
        assert float(np.abs(got - want).max()) < 1e-4


def test_onnx_options_that_do_not_apply_are_usage_errors(tmp_path: Path, tiny_model: Path) -> None:
    result = invoke("export", tiny_model, "--onnx", "--half", "-o", tmp_path / "m.onnx")
    assert result.exit_code == 2 and "--half do not apply" in result.output
    assert not (tmp_path / "m.onnx").exists()


def test_without_the_extra_it_says_how_to_install_it(
    tmp_path: Path, tiny_model: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx now raises ImportError
    result = invoke("export", tiny_model, "--onnx", "-o", tmp_path / "m.onnx")
    assert result.exit_code == 2 and "pip install 'graspbag[onnx]'" in result.output
    assert not (tmp_path / "m.onnx").exists()


def test_bench_model_times_onnxruntime_beside_the_fused_engine() -> None:
    _onnx()
    result = invoke(
        "bench", "model", "--precision", "fp32", "--hypotheses", "2", "--input-px", "64", "--batch-size", "1",
        "--repeats", "1", "--warmup", "0", "--device", "cpu", "--json", "--engine", "all",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    r = json.loads(result.output.strip().splitlines()[-1])
    assert r["fcrn_ms_per_frame_by_engine"]["onnxruntime"]["fp32"] > 0
    assert (
        r["speedup_over_fused_fp32"]["fused fp32"] == 1.0
        and r["speedup_over_fused_fp32"]["onnxruntime fp32"] > 0
    )
    assert "onnxruntime fp32" in result.output


def test_the_onnxruntime_engine_runs_the_exported_graph_in_run_and_evaluate(
    tiny_model: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _onnx()
    from graspbag.io.outputs import run_metadata
    from tests.helpers import FIXTURES, graspbag_run

    monkeypatch.setenv("GRASPBAG_CACHE_DIR", str(tmp_path / "cache"))
    fused, _ = graspbag_run(FIXTURES / "ros1.bag", tmp_path / "f.mcap", tiny_model, "--precision", "fp32")
    assert fused.exit_code == 0, fused.output
    ort, summary = graspbag_run(
        FIXTURES / "ros1.bag", tmp_path / "o.mcap", tiny_model, "--engine", "onnxruntime"
    )
    assert ort.exit_code == 0, ort.output
    assert summary["frames_ok"] == summary["frames_in"] > 0 and summary["precision"] == "fp32"
    assert run_metadata(tmp_path / "o.mcap")["graspbag.run"]["engine"] == "onnxruntime"
    assert len(list((tmp_path / "cache" / "onnxruntime").glob("*.onnx"))) == 1  # exported once, kept
    compared = invoke("compare", tmp_path / "f.mcap", tmp_path / "o.mcap", "--json", tmp_path / "c.json")
    assert compared.exit_code == 0, compared.output
    assert json.loads((tmp_path / "c.json").read_text())["overall"]["top1_agreement"] == 1.0
    for precision in ("bf16", "int8"):
        refused, _ = graspbag_run(
            FIXTURES / "ros1.bag",
            tmp_path / "x.mcap",
            tiny_model,
            "--engine",
            "onnxruntime",
            "--precision",
            precision,
        )
        assert refused.exit_code == 2 and "not available in onnxruntime" in refused.output, refused.output
    assert invoke("synth", tmp_path / "data", "--objects-per-class", "1", "--views", "1").exit_code == 0
    ev = invoke(
        "evaluate",
        tmp_path / "data",
        "--model",
        tiny_model,
        "--whole",
        "--engine",
        "onnxruntime",
        "--device",
        "cpu",
    )
    assert ev.exit_code == 0, ev.output
