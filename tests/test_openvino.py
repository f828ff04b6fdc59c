"""The openvino engine: the network converted once (cached as IR, a damaged entry converted again), the
same maps and outputs as the fused engine, in run, evaluate and the benches; precisions decided from
what OpenVINO reports for this CPU (both branches: the one this CPU takes runs, the other is refused);
without the extra, a usage error that says how to install it, before any model loads."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from graspbag.model import openvino_engine as ove
from graspbag.model.checkpoint import load_checkpoint
from tests.helpers import FIXTURES, evaluate_fold, graspbag_run, invoke, viewer

needs_openvino = pytest.mark.skipif(not ove.installed(), reason=f"needs OpenVINO: {ove.INSTALL}")


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("GRASPBAG_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache" / "openvino"


@needs_openvino
def test_the_network_is_converted_once_and_computes_torchs_maps(
    tiny_model: Path, cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    ckpt = load_checkpoint(tiny_model)
    net = ckpt.build_for("fp32", "openvino")
    [xml] = cache.glob("*.xml")
    assert xml.name.startswith(ckpt.sha256[:24]) and xml.with_suffix(".bin").is_file()
    x = torch.randint(0, 256, (3, 3, 64, 64), dtype=torch.uint8, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        want = ckpt.build()(x).maps
    got = net(x)
    assert got.dtype == torch.float32 and got.shape == want.shape
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
    assert net(x[:1]).shape[0] == 1  # a dynamic batch

    def no_conversion(*args: object) -> None:
        raise AssertionError("converted again although the cache holds the network")

    monkeypatch.setattr(ove, "convert", no_conversion)
    torch.testing.assert_close(ckpt.build_for("fp32", "openvino")(x), want, rtol=1e-4, atol=1e-5)
    xml.write_text("not an OpenVINO model")  # a damaged entry: converted again, and rewritten
    monkeypatch.undo()
    monkeypatch.setenv("GRASPBAG_CACHE_DIR", str(cache.parent))
    torch.testing.assert_close(ckpt.build_for("fp32", "openvino")(x), want, rtol=1e-4, atol=1e-5)
    assert xml.read_text().startswith("<?xml")


@needs_openvino
def test_run_and_evaluate_with_the_openvino_engine_give_the_fused_engines_results(
    tiny_model: Path, cache: Path, tmp_path: Path
) -> None:
    from graspbag.io.outputs import run_metadata

    fused, _ = graspbag_run(FIXTURES / "ros1.bag", tmp_path / "f.mcap", tiny_model, "--precision", "fp32")
    assert fused.exit_code == 0, fused.output
    ov, summary = graspbag_run(
        FIXTURES / "ros1.bag", tmp_path / "o.mcap", tiny_model, "--precision", "fp32", "--engine", "openvino"
    )
    assert ov.exit_code == 0, ov.output
    assert summary["frames_ok"] == summary["frames_in"] > 0
    assert run_metadata(tmp_path / "o.mcap")["graspbag.run"]["engine"] == "openvino"
    [seen] = viewer(tmp_path / "o.mcap")
    assert seen["undecodable"] == 0 and seen["unpaired"] == 0, seen
    compared = invoke("compare", tmp_path / "f.mcap", tmp_path / "o.mcap", "--json", tmp_path / "c.json")
    assert compared.exit_code == 0, compared.output
    report = json.loads((tmp_path / "c.json").read_text())
    assert report["overall"]["top1_agreement"] == 1.0, report["overall"]

    assert invoke("synth", tmp_path / "data", "--objects-per-class", "1", "--views", "1").exit_code == 0
    figures = {
        e: evaluate_fold(tmp_path / "data", tiny_model, tmp_path / f"{e}.json", "--engine", e)
        for e in ("fused", "openvino")
    }
    assert figures["openvino"]["top1"] == figures["fused"]["top1"]


@needs_openvino
@pytest.mark.parametrize("precision", ["bf16", "fp16"])
def test_a_precision_openvino_lacks_here_is_refused_naming_what_it_has(
    precision: str, tiny_model: Path, cache: Path, tmp_path: Path
) -> None:
    ok, _ = ove.support(precision)
    if ok:  # this CPU computes it (bf16 on AMX or AVX-512 BF16 parts): it runs, near fp32
        x = torch.randint(0, 256, (2, 3, 64, 64), dtype=torch.uint8)
        ckpt = load_checkpoint(tiny_model)
        with torch.no_grad():
            want = ckpt.build()(x).maps
        got = ckpt.build_for(precision, "openvino")(x)
        assert float((got - want).abs().max()) < 0.05 * float(want.abs().max()) + 1e-3
        return
    result, _ = graspbag_run(
        FIXTURES / "ros1.bag", tmp_path / "o.mcap", tiny_model, "--precision", precision, "--engine", "openvino",
        "--device", "cpu",
    )  # fmt: skip
    assert result.exit_code == 2, result.output
    assert (
        f"--precision {precision} is not available in OpenVINO" in result.output and "fp32" in result.output
    )
    assert not (tmp_path / "o.mcap").exists()


def test_without_openvino_the_engine_and_int8_are_usage_errors_that_say_how_to_install(
    tiny_model: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from graspbag.model import precision

    monkeypatch.setattr(ove, "installed", lambda: False)
    monkeypatch.setattr(ove, "capabilities", lambda: frozenset())
    for extra in (["--engine", "openvino"], ["--precision", "int8"]):
        result, _ = graspbag_run(
            FIXTURES / "ros1.bag", tmp_path / "o.mcap", tiny_model, *extra, "--device", "cpu"
        )
        assert result.exit_code == 2, result.output
        assert "pip install 'graspbag[openvino]'" in result.output, result.output
        assert not (tmp_path / "o.mcap").exists()
    assert not precision.cpu_int8().ok
    export = invoke(
        "export", tiny_model, "-o", tmp_path / "x.pt", "--int8", "--calibrate", FIXTURES / "ros1.bag"
    )
    assert export.exit_code == 2 and "pip install 'graspbag[openvino]'" in export.output
    assert not (tmp_path / "x.pt").exists()


@needs_openvino
def test_openvino_is_for_the_cpu(tiny_model: Path, tmp_path: Path) -> None:
    result, _ = graspbag_run(
        FIXTURES / "ros1.bag", tmp_path / "o.mcap", tiny_model, "--engine", "openvino", "--device", "cuda:0"
    )
    assert result.exit_code == 2 and ("runs on the CPU" in result.output or "no CUDA" in result.output)


@needs_openvino
def test_bench_model_times_every_engine_and_precision_in_one_run(cache: Path) -> None:
    result = invoke(
        "bench", "model", "--precision", "all", "--engine", "all", "--hypotheses", "2", "--input-px", "64",
        "--batch-size", "1", "--repeats", "1", "--warmup", "0", "--device", "cpu", "--json",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    r = json.loads(result.output.strip().splitlines()[-1])
    engines = r["fcrn_ms_per_frame_by_engine"]
    assert engines["fused"]["fp32"] > 0 and engines["openvino"]["fp32"] > 0
    assert ("int8" in engines["openvino"]) == ove.support("int8")[0]
    assert ("bf16" in engines["openvino"]) == ove.support("bf16")[0]
    assert r["speedup_over_fused_fp32"]["fused fp32"] == 1.0
    assert "openvino fp32" in result.output


@needs_openvino
def test_bench_model_sets_auto_s_choice_against_every_engine(cache: Path) -> None:
    """``--engine auto``: timed as all, and the engine run --engine auto picks for this network, with its
    time in the same turns against the best there."""
    result = invoke(
        "bench", "model", "--precision", "fp32", "--engine", "auto", "--hypotheses", "2", "--input-px", "64",
        "--batch-size", "2", "--repeats", "1", "--warmup", "0", "--device", "cpu", "--json",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    r = json.loads(result.output.strip().splitlines()[-1])
    a = r["auto"]
    timed = {f"{e} {p}" for e, each in r["fcrn_ms_per_frame_by_engine"].items() for p in each}
    assert a["best"] in timed and f"{a['choice']['engine']} {a['choice']['precision']}" in timed
    assert 0 < a["of_best"] <= 1.0 and a["choice"]["ms_per_frame"]
    assert "auto chose" in result.output


@needs_openvino
def test_bench_pipeline_runs_each_engine_and_the_startup_bench_reads_the_cache(
    tiny_model: Path, cache: Path
) -> None:
    result = invoke(
        "bench", "pipeline", "--model", tiny_model, "--frames", "8", "--repeats", "1", "--io-threads", "1",
        "--precision", "fp32", "--engine", "all", "--device", "cpu", "--json",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    r = json.loads(result.output.strip().splitlines()[-1])
    from graspbag.model import onnxruntime_engine

    want = {"fused fp32", "openvino fp32"} | (
        {"onnxruntime fp32"} if onnxruntime_engine.installed() else set()
    )
    assert set(r["by_precision"]) == want
    assert all(f["pipeline_fps"] > 0 for f in r["by_precision"].values())
    # what run --engine auto picks, beside the runs timed: its pick's frames/s against the best candidate's
    auto = r["auto"]
    pick = f"{auto['choice']['engine']} {auto['choice']['precision']}"
    assert pick in want and auto["pipeline_fps"] == r["by_precision"][pick]["pipeline_fps"]
    assert auto["best_pipeline_fps"] == max(f["pipeline_fps"] for f in r["by_precision"].values())
    assert auto["of_best"] == round(auto["pipeline_fps"] / auto["best_pipeline_fps"], 3)
    assert f"auto picks {pick} here" in result.output
    start = invoke("bench", "startup", "--model", tiny_model, "--warm", "1", "--engine", "openvino", "--json")
    assert start.exit_code == 0, start.output
    s = json.loads(start.output.strip().splitlines()[-1])
    assert s["engine"] == "openvino" and [row["state"] for row in s["runs"]] == ["cold", "warm"]


@needs_openvino
@pytest.mark.parametrize("reported", [{"FP32", "INT8"}, {"FP32", "BF16", "INT8"}])
def test_bf16_in_openvino_follows_what_openvino_reports_for_the_cpu(
    reported: set[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Both branches on every CPU: OpenVINO's capabilities decide, and the CLI refuses what is missing."""
    from click import UsageError
    from graspbag.cli.options import require_precision

    monkeypatch.setattr(ove, "capabilities", lambda: frozenset(reported))
    ok, why = ove.support("bf16")
    assert ok == ("BF16" in reported), why
    if ok:
        require_precision("cpu", "bf16", "openvino")
        assert "computes bf16" in why
    else:
        with pytest.raises(UsageError, match=r"not available in OpenVINO.*it has: fp32, int8"):
            require_precision("cpu", "bf16", "openvino")


@needs_openvino
def test_when_openvino_cannot_write_its_ir_the_export_fails_in_one_line_and_a_run_still_runs(
    tiny_model: Path, cache: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import openvino as ov

    def full(*args: object, **kwargs: object) -> None:
        raise RuntimeError("Exception from src/core/src/pass/serialize.cpp: No space left on device")

    monkeypatch.setattr(ov, "save_model", full)
    out = tmp_path / "i8.pt"
    result = invoke("export", tiny_model, "-o", out, "--int8", "--calibrate", FIXTURES / "ros1.bag",
                    "--calibration-images", "2")  # fmt: skip
    assert result.exit_code == 1 and "OpenVINO could not write the network there" in result.output
    assert "Traceback" not in result.output and not out.exists()
    net = load_checkpoint(tiny_model).build_for("fp32", "openvino")  # the cache is skipped, not fatal
    assert net(torch.zeros(1, 3, 64, 64, dtype=torch.uint8)).shape[0] == 1
    assert not list(cache.glob("*.xml"))


@needs_openvino
def test_batches_in_flight_give_the_one_at_a_time_output_and_account_for_every_frame(
    tiny_model: Path, cache: Path, tmp_path: Path
) -> None:
    """Two batches through OpenVINO's two streams at once: the same hypotheses in the same order as one
    batch at a time (to float rounding), the choice in the metadata and the summary; a cancel mid-run still accounts for
    every frame read; the network gives the same maps from several threads at once; and more than one
    in flight for an engine that runs one is refused."""
    import concurrent.futures

    from graspbag.io.outputs import HYPOTHESES, records, run_metadata
    from graspbag.model.inference import Engine
    from graspbag.run.cancel import Cancel
    from graspbag.run.config import RunConfig
    from graspbag.run.pipeline import run

    outs = {}
    for n in (1, 2):
        out = tmp_path / f"in-flight-{n}.mcap"
        result, summary = graspbag_run(
            FIXTURES / "ros1.bag", out, tiny_model, "--engine", "openvino", "--precision", "fp32",
            "--batch-size", "2", "--in-flight", str(n),
        )  # fmt: skip
        assert result.exit_code == 0, result.output
        assert summary["in_flight"] == n and summary["frames_ok"] == summary["frames_in"] > 4
        assert json.loads(run_metadata(out)["graspbag.run"]["batches_in_flight"])["n"] == n
        outs[n] = [(t, r["hypotheses"]) for t, _, r in records(out, HYPOTHESES)]
    # the same hypotheses; fp32 sums in another order on one thread a stream (float rounding, ~1e-7)
    assert [(t, [(h["index"], h["valid"], h["reason"]) for h in hs]) for t, hs in outs[1]] == [
        (t, [(h["index"], h["valid"], h["reason"]) for h in hs]) for t, hs in outs[2]
    ]
    for (_, one), (_, two) in zip(outs[1], outs[2], strict=True):
        for a, b in zip(one, two, strict=True):
            assert a["peak"] == pytest.approx(b["peak"], rel=1e-4)
            assert a["nll"] == pytest.approx(b["nll"], rel=1e-4)
            if a["valid"]:
                assert a["grasp"] == pytest.approx(b["grasp"], abs=1e-3)
    assert "2 batches in flight" in result.output

    cancel = Cancel()
    config = RunConfig(
        FIXTURES / "ros1.bag", tmp_path / "c.mcap", checkpoint=tiny_model, batch_size=1, device="cpu",
        engine=Engine.OPENVINO, in_flight=2,
    )  # fmt: skip
    cancelled = run(config, lambda done, total: cancel.cancel() if done >= 1 else None, cancel)
    assert cancelled.status == "interrupted"
    assert cancelled.frames_in == cancelled.frames_ok + cancelled.frames_failed

    net = load_checkpoint(tiny_model).build_for("fp32", "openvino", streams=2)
    x = torch.randint(0, 256, (6, 3, 64, 64), dtype=torch.uint8, generator=torch.Generator().manual_seed(4))
    want = net(x)
    with concurrent.futures.ThreadPoolExecutor(4) as pool:
        for got in pool.map(lambda _: net(x), range(8)):
            torch.testing.assert_close(got, want, rtol=0, atol=0)

    refused, _ = graspbag_run(FIXTURES / "ros1.bag", tmp_path / "f.mcap", tiny_model, "--engine", "fused",
                              "--in-flight", "2")  # fmt: skip
    assert refused.exit_code == 1 and "the fused engine runs one batch at a time" in refused.output


@needs_openvino
def test_bench_pipeline_times_batches_in_flight_against_one_at_a_time_in_the_same_turns(
    tiny_model: Path, cache: Path
) -> None:
    result = invoke(
        "bench", "pipeline", "--model", tiny_model, "--frames", "8", "--repeats", "1", "--io-threads", "1",
        "--precision", "fp32", "--engine", "openvino", "--device", "cpu", "--in-flight", "1,2", "--json",
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    r = json.loads(result.output.strip().splitlines()[-1])
    assert set(r["by_precision"]) == {"fp32 in flight 1", "fp32 in flight 2"}
    assert r["in_flight"] == {"fp32 in flight 1": 1, "fp32 in flight 2": 2}
    [(label, paired)] = r["in_flight_paired"].items()
    assert label == "fp32 in flight 2" and len(paired["per_turn"]) == 1 and paired["geomean"] > 0
    assert "against the first, turn by turn" in result.output
    assert all(f["pipeline_fps"] > 0 for f in r["by_precision"].values())
    bad = invoke("bench", "pipeline", "--model", tiny_model, "--in-flight", "0,2")
    assert bad.exit_code == 2 and "at least 1 each" in bad.output


@needs_openvino
def test_frames_that_fail_before_the_network_keep_their_place_among_batches_in_flight(
    tiny_model: Path, cache: Path, tmp_path: Path
) -> None:
    """Undecodable frames among good ones, batches of two, two in flight: the output holds every
    frame's record in the order one batch at a time writes them."""
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from graspbag.schemas import protobuf_schema
    from mcap.reader import make_reader
    from mcap.writer import Writer

    rng = np.random.default_rng(5)
    p = tmp_path / "mixed.mcap"
    with p.open("wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("foxglove.RawImage", "protobuf", protobuf_schema(RawImage))
        ch = w.register_channel("/cam", "protobuf", schema)
        for i in range(14):
            data = rng.integers(0, 255, 96 * 128 * 3, dtype=np.uint8).tobytes()
            bad = i in (3, 4, 9)
            m = RawImage(width=128, height=96, encoding="rgb8", step=384, data=data[:100] if bad else data)
            w.add_message(ch, 100 + i, m.SerializeToString(), 100 + i)
        w.finish()
    order = {}
    for n in (1, 2):
        out = tmp_path / f"o{n}.mcap"
        result, summary = graspbag_run(
            p, out, tiny_model, "--engine", "openvino", "--precision", "fp32", "--batch-size", "2",
            "--in-flight", str(n),
        )  # fmt: skip
        assert result.exit_code == 3, result.output
        assert (summary["frames_in"], summary["frames_ok"], summary["frames_failed"]) == (14, 11, 3)
        with out.open("rb") as f:
            order[n] = [
                (c.topic, m.log_time)
                for _, c, m in make_reader(f).iter_messages(log_time_order=False)
                if c.topic.endswith(("/hypotheses", "/errors"))
            ]
    assert order[1] == order[2] and len(order[1]) == 14
