"""``--engine auto``: the candidates this CPU and checkpoint have (both sides of every hardware branch,
whatever this machine is), the measurement, the cache, and a run that says what it chose."""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from graspbag.model import autoengine
from graspbag.model.checkpoint import load_checkpoint
from graspbag.model.config import Precision
from graspbag.model.inference import Engine
from tests.helpers import FIXTURES, evaluate_fold, graspbag_run, invoke

CPU = torch.device("cpu")


@pytest.fixture(autouse=True)
def _cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    cache = tmp_path / "cache"
    monkeypatch.setenv("GRASPBAG_CACHE_DIR", str(cache))
    return cache


@pytest.mark.parametrize("native", [True, False], ids=["native-bf16", "no-bf16"])
def test_the_candidates_follow_the_cpu(
    tiny_model: Path, monkeypatch: pytest.MonkeyPatch, native: bool
) -> None:
    """bf16 on the fused engine only where the CPU computes it natively; int8 only with a measured
    int8 network; the peer runtimes only where installed."""
    from graspbag.model import onnxruntime_engine, openvino_engine

    monkeypatch.setattr(autoengine, "native_bf16", lambda: native)
    found, skipped = autoengine.candidates(load_checkpoint(tiny_model), CPU, None)
    assert (Engine.FUSED, Precision.FP32) in found
    assert ((Engine.FUSED, Precision.BF16) in found) is native
    assert native or "no native bf16" in skipped["fused bf16"]
    assert "carries no int8 network" in skipped["openvino int8"]
    assert ((Engine.ONNXRUNTIME, Precision.FP32) in found) is onnxruntime_engine.installed()
    assert ((Engine.OPENVINO, Precision.FP32) in found) is openvino_engine.installed()
    only, _ = autoengine.candidates(load_checkpoint(tiny_model), CPU, Precision.FP32)
    assert {p for _, p in only} == {Precision.FP32}


def test_an_int8_network_is_a_candidate_only_with_its_agreement_measured(tiny_model: Path) -> None:
    from dataclasses import replace

    ckpt = load_checkpoint(tiny_model)
    carrying = replace(ckpt, int8_openvino={"xml": b"", "bin": b""})
    assert "agreement with fp32 was not measured" in (autoengine._int8_unusable(carrying) or "")
    low = replace(carrying, provenance={**ckpt.provenance, "int8": {"agreement": 0.9}})
    assert "agrees with fp32 on 0.90" in (autoengine._int8_unusable(low) or "")
    good = replace(carrying, provenance={**ckpt.provenance, "int8": {"agreement": 0.99}})
    assert autoengine._int8_unusable(good) is None
    # the gate is auto's own choice of precision: --precision int8 asked for it, whatever it agreed on
    assert autoengine._int8_unusable(low, gated=False) is None
    assert "carries no int8 network" in (autoengine._int8_unusable(ckpt, gated=False) or "")


def test_precision_int8_runs_an_int8_network_auto_would_not_choose(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """cornell-sample's int8 network agrees with fp32 under the 0.98 auto asks (0.94): a plain run leaves
    it out, --precision int8 with the default --engine auto runs it (in OpenVINO, the only engine)."""
    from graspbag.model import openvino_engine
    from graspbag.model.shipped import resolve_model

    if not openvino_engine.installed() or not openvino_engine.support(Precision.INT8)[0]:
        pytest.skip("needs OpenVINO with int8 on this CPU")
    ckpt = load_checkpoint(resolve_model("cornell-sample"))
    gated = ckpt.provenance["int8"]["agreement"] < autoengine.MIN_INT8_AGREEMENT  # 0.94 when written
    found, skipped = autoengine.candidates(ckpt, CPU, None)
    assert ((Engine.OPENVINO, Precision.INT8) in found) is not gated
    assert not gated or "agrees with fp32" in skipped["openvino int8"]
    assert autoengine.candidates(ckpt, CPU, Precision.INT8)[0] == [(Engine.OPENVINO, Precision.INT8)]
    monkeypatch.delenv("GRASPBAG_ENGINE")
    result, summary = graspbag_run(
        FIXTURES / "foxglove_json.mcap", tmp_path / "o.mcap", "cornell-sample", "--precision", "int8"
    )
    assert result.exit_code == 0, result.output
    choice = summary["engine_choice"]
    assert (choice["engine"], choice["precision"]) == ("openvino", "int8")
    assert summary["frames_ok"] == summary["frames_in"] > 0


def test_the_fastest_is_chosen_once_and_remembered(
    tiny_model: Path, _cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    ckpt = load_checkpoint(tiny_model)
    found, _ = autoengine.candidates(ckpt, CPU, Precision.FP32)
    if len(found) < 2:
        pytest.skip(
            "one engine installed: nothing to choose between (install the [onnx] or [openvino] extra)"
        )
    first = autoengine.choose(ckpt, CPU, Precision.FP32, 2, ckpt.config.input_px)
    assert not first.from_cache and set(first.ms_per_frame) == {f"{e.value} {p.value}" for e, p in found}
    assert first.ms_per_frame[first.name] == min(first.ms_per_frame.values())
    assert "the fastest here" in first.why
    timed: list[str] = []

    def counted(*args: object) -> Callable[[], float]:
        timed.append("x")
        return lambda: 1.0

    monkeypatch.setattr(autoengine, "_pass", counted)
    again = autoengine.choose(ckpt, CPU, Precision.FP32, 2, ckpt.config.input_px)
    assert again.from_cache and again.name == first.name and timed == []
    other = autoengine.choose(ckpt, CPU, Precision.FP32, 3, ckpt.config.input_px)  # another batch size
    assert not other.from_cache and timed
    (entry,) = [
        p
        for p in (_cache / "auto").iterdir()
        if json.loads(p.read_text())["ms_per_frame"] == first.ms_per_frame
    ]
    entry.write_text("{damaged")
    assert not autoengine.choose(ckpt, CPU, Precision.FP32, 2, ckpt.config.input_px).from_cache


def test_the_candidates_are_timed_in_turns(
    tiny_model: Path, _cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The machines' speed drifts (20-30 % within minutes): an untimed and a timed pass of every
    candidate a turn, each turn starting one further on, so a slow spell falls on all of them. Here the
    machine slows 10 % with every pass and the fused engine (1.0 ms a pass) is timed first, the others
    (0.9) after it: timed one after another, fused would win (its median 1.1^2 against 0.9 x 1.1^5 at the
    least); in turns the faster wins. A candidate that fails while it is timed is left out with why."""
    ckpt = load_checkpoint(tiny_model)
    found, _ = autoengine.candidates(ckpt, CPU, Precision.FP32)
    if len(found) < 2:
        pytest.skip(
            "one engine installed: nothing to choose between (install the [onnx] or [openvino] extra)"
        )
    passes: list[str] = []

    def drifting(
        ckpt: object, device: object, engine: Engine, p: Precision, px: object, streams: int, stack: object
    ) -> Callable[[], float]:
        def timed() -> float:
            passes.append(engine.value)
            if engine is Engine.ONNXRUNTIME:
                raise RuntimeError("its own error")
            return (1.0 if engine is Engine.FUSED else 0.9) * 1.1 ** len(passes)

        return timed

    monkeypatch.setattr(autoengine, "_pass", drifting)
    choice = autoengine.choose(ckpt, CPU, Precision.FP32, 2, ckpt.config.input_px)
    assert choice.engine != "fused", choice.ms_per_frame
    names = [e.value for e, _ in found]
    assert passes[:2] == ["fused", "fused"]  # its untimed pass, then its timed one
    fused = [i for i, e in enumerate(passes) if e == "fused"]
    assert fused[2] > passes.index(names[1]) and len(fused) == 2 * autoengine.TIMED  # in turns
    if "onnxruntime" in names:
        assert "onnxruntime fp32" not in choice.ms_per_frame
        assert "its own error" in choice.skipped["onnxruntime fp32"]


def test_openvino_is_timed_with_the_runs_batches_in_flight(
    tiny_model: Path, _cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A run puts two batches through OpenVINO's streams at once: auto times it so (and only it), and
    remembers that apart from the one-at-a-time measurement; a streamed timing is a real one."""
    from graspbag.model import openvino_engine

    if not openvino_engine.installed():
        pytest.skip("needs OpenVINO (the [openvino] extra)")
    ckpt = load_checkpoint(tiny_model)
    pixels = torch.randint(0, 256, (2, 3, ckpt.config.input_px, ckpt.config.input_px), dtype=torch.uint8)
    with contextlib.ExitStack() as stack:
        streamed = autoengine._pass(ckpt, CPU, Engine.OPENVINO, Precision.FP32, pixels, 2, stack)()
    assert 0 < streamed < float("inf")
    seen: list[tuple[str, int]] = []

    def timed(
        ckpt: object, device: object, engine: Engine, p: object, px: object, streams: int, stack: object
    ) -> Callable[[], float]:
        seen.append((engine.value, streams))
        return lambda: 1.0 if engine is Engine.OPENVINO else 2.0

    monkeypatch.setattr(autoengine, "_pass", timed)
    two = autoengine.choose(ckpt, CPU, Precision.FP32, 2, ckpt.config.input_px, in_flight=2)
    assert ("openvino", 2) in seen and all(s == 1 for e, s in seen if e != "openvino")
    assert two.name == "openvino fp32" and "OpenVINO with 2 batches in flight" in two.why
    seen.clear()
    one = autoengine.choose(ckpt, CPU, Precision.FP32, 2, ckpt.config.input_px, in_flight=1)
    assert not one.from_cache and ("openvino", 1) in seen and "in flight" not in one.why
    assert autoengine.choose(ckpt, CPU, Precision.FP32, 2, ckpt.config.input_px, in_flight=2).from_cache


def test_a_run_with_engine_auto_says_what_it_chose(tmp_path: Path, tiny_model: Path) -> None:
    result, summary = graspbag_run(
        FIXTURES / "foxglove_json.mcap", tmp_path / "o.mcap", tiny_model, "--engine", "auto"
    )
    assert result.exit_code == 0, result.output
    choice = summary["engine_choice"]
    assert f"engine auto: {choice['engine']} {choice['precision']}" in result.output
    from graspbag.io.outputs import run_metadata

    run = run_metadata(tmp_path / "o.mcap")["graspbag.run"]
    assert run["engine"] == choice["engine"] and run["precision"] == choice["precision"]
    assert json.loads(run["engine_choice"])["why"] == choice["why"]


def test_auto_is_the_default_of_run_and_is_remembered(
    tmp_path: Path, tiny_model: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Without GRASPBAG_ENGINE (which the suite sets), a plain graspbag run chooses its engine: the
    choice is in the summary and the metadata; the second run takes it from the cache."""
    monkeypatch.delenv("GRASPBAG_ENGINE")
    monkeypatch.setenv("GRASPBAG_CACHE_DIR", str(tmp_path / "cache"))
    choices = []
    for k in range(2):
        result, summary = graspbag_run(FIXTURES / "foxglove_json.mcap", tmp_path / f"o{k}.mcap", tiny_model)
        assert result.exit_code == 0, result.output
        choices.append(summary["engine_choice"])
        assert "engine auto:" in result.output
    if "the only candidate" not in choices[0]["why"]:  # measured once (with OpenVINO or onnxruntime)
        assert not choices[0].get("from_cache") and choices[1]["from_cache"]
    assert (choices[1]["engine"], choices[1]["precision"]) == (choices[0]["engine"], choices[0]["precision"])
    monkeypatch.setenv("GRASPBAG_ENGINE", "eager")  # the variable names another default
    result, summary = graspbag_run(FIXTURES / "foxglove_json.mcap", tmp_path / "e.mcap", tiny_model)
    assert result.exit_code == 0 and not summary.get("engine_choice")
    from graspbag.io.outputs import run_metadata

    assert run_metadata(tmp_path / "e.mcap")["graspbag.run"]["engine"] == "eager"


def test_evaluate_with_engine_auto_gives_the_fused_engines_figures(
    tmp_path: Path, tiny_model: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("GRASPBAG_CACHE_DIR", str(tmp_path / "cache"))
    assert invoke("synth", tmp_path / "data", "--objects-per-class", "1", "--views", "1").exit_code == 0
    figures = {
        e: evaluate_fold(tmp_path / "data", tiny_model, tmp_path / f"{e}.json", "--engine", e)
        for e in ("fused", "auto")
    }
    assert figures["auto"]["top1"] == figures["fused"]["top1"]
