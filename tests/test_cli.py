from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from graspbag.cli.main import cli

from graspbag import __version__
from tests.helpers import bf16_kernels


def test_help_and_version() -> None:
    runner = CliRunner()
    result = runner.invoke(cli, ["--help"])
    assert result.exit_code == 0 and "Exit codes" in result.output
    result = runner.invoke(cli, ["--version"])
    assert result.exit_code == 0 and __version__ in result.output


def test_bench_ranking_json_is_the_last_line() -> None:
    result = CliRunner().invoke(
        cli, ["bench", "ranking", "--json", "--repeats", "1", "--warmup", "0", "--batch-size", "2"]
    )
    assert result.exit_code == 0, result.output
    last = json.loads(result.output.strip().splitlines()[-1])
    assert last["bench"] == "ranking"
    assert set(last["ms_per_frame"]) == {"1", "5", "10", "20", "40"}
    assert all(v > 0 for v in last["ms_per_frame"].values())
    assert set(last["score_ms_per_frame"]) == {"template", "nll", "peak", "consensus", "learned", "local"}
    assert all(set(v) == set(last["ms_per_frame"]) for v in last["score_ms_per_frame"].values())
    assert last["threads"] >= 1
    assert {"cpu_vendor", "cpu_family", "cpu_model_number", "cpu_generation"} <= set(last["machine"])


def test_bench_ranking_of_a_models_own_maps_counts_its_heads_times_the_views() -> None:
    """``--model``: the model's maps of generated frames at 1, 4 and 8 views, ranked with its own
    ranking; the ranking alone and with the views mapped back, per frame."""
    args = ["bench", "ranking", "--model", "demo", "--json", "--repeats", "1", "--warmup", "0"]
    result = CliRunner().invoke(cli, [*args, "--batch-size", "2"])
    assert result.exit_code == 0, result.output
    last = json.loads(result.output.strip().splitlines()[-1])
    assert last["bench"] == "ranking" and last["model"] == "demo.pt" and last["batch_size"] == 2
    assert set(last["ms_per_frame"]) == set(last["with_views_ms_per_frame"]) == {"1", "4", "8"}
    assert all(v > 0 for v in [*last["ms_per_frame"].values(), *last["with_views_ms_per_frame"].values()])
    heads = last["heads"]
    assert f"x8 ({8 * heads:2d} hypotheses)" in result.output and heads == 5
    assert all(v >= 1 for v in last["em_iterations"].values())


@pytest.mark.parametrize(
    ("vendor", "family", "model", "generation"),
    [("AuthenticAMD", 23, 49, "Zen 2"), ("AuthenticAMD", 25, 1, "Zen 3"), ("GenuineIntel", 6, 143,
     "Sapphire Rapids"), ("GenuineIntel", 6, 999, "family 6 model 999")],
)  # fmt: skip
def test_the_cpu_generation_is_read_from_cpuinfo(
    tmp_path: Path, vendor: str, family: int, model: int, generation: str
) -> None:
    """Two machines both called "AMD EPYC" are told apart (their int8 speed-ups were 1.01x and 2.08x)."""
    from graspbag.model.hardware import cpu_id

    info = tmp_path / "cpuinfo"
    info.write_text(
        f"processor\t: 0\nvendor_id\t: {vendor}\ncpu family\t: {family}\nmodel\t\t: {model}\n"
        "model name\t: AMD EPYC\n\nprocessor\t: 1\nvendor_id\t: Other\n"
    )
    found = cpu_id(str(info))
    assert found is not None and (found.vendor, found.family, found.model) == (vendor, family, model)
    assert found.generation == generation
    assert cpu_id(str(tmp_path / "absent")) is None


def last_json(output: str) -> dict[str, Any]:
    value: dict[str, Any] = json.loads(output.strip().splitlines()[-1])
    return value


@pytest.mark.parametrize("engine", ["fused", "eager"])
def test_bench_model_json(engine: str) -> None:
    args = (
        "bench model --json --input-px 64 --batch-size 1 --repeats 1 --warmup 0 --precision fp32 --device cpu "
        f"--engine {engine}"
    )
    result = CliRunner().invoke(cli, args.split())
    assert result.exit_code == 0, result.output
    r = last_json(result.output)
    assert r["bench"] == "model" and r["precision"] == "fp32" and r["batch_size"] == 1
    for key in ("fcrn_ms_per_frame", "resnet50_ms_per_frame", "ratio", "decoder_fast_ms", "decoder_naive_ms"):
        assert r[key] > 0
    assert r["engine"] == engine
    # the fused fast decoder and the eager naive one compute the same function
    assert r["decoder_max_abs_diff"] < 1e-4 * max(1.0, r["decoder_max_abs"])


def test_bench_pipeline_json() -> None:
    args = "bench pipeline --json --frames 8 --batch-size 4 --repeats 1 --device cpu"
    result = CliRunner().invoke(cli, args.split())
    assert result.exit_code == 0, result.output
    r = last_json(result.output)
    assert r["bench"] == "pipeline" and r["frames"] == 8
    assert r["pipeline_fps"] > 0 and r["model_fps"] > 0
    assert set(r["io_threads_fps"]) == {"1", "2"} and r["maps_from"] == "trained model demo.pt"
    from graspbag.run.sinks import CPU_STAGES

    assert set(r["overhead_cpu_ms_by_stage"]) == set(CPU_STAGES)
    assert r["overhead_cpu_ms_by_stage"]["decode"] > 0 and r["overhead_cpu_ms_by_stage"]["ranking"] > 0


def test_bench_pipeline_ranks_the_cached_paper_model(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """--paper-model takes the checkpoint `bench paper-model` cached (here the demo weights stand in for
    it), and says so; without one it says the maps are random weights' noise."""
    import shutil

    from graspbag.model.shipped import demo_checkpoint

    monkeypatch.setenv("GRASPBAG_CACHE_DIR", str(tmp_path))
    args = "bench pipeline --json --frames 4 --batch-size 4 --repeats 1 --io-threads 1 --device cpu --paper-model"
    shutil.copy(demo_checkpoint(), tmp_path / "paper-synth-m10.pt")
    result = CliRunner().invoke(cli, args.split())
    assert result.exit_code == 0, result.output
    r = last_json(result.output)
    assert r["maps_from"] == "trained model paper-synth-m10.pt" and r["model"] == str(
        tmp_path / "paper-synth-m10.pt"
    )
    assert len(r["forward_fps_between_runs"]) == 2  # before the one run and after it
    assert r["output_bytes"] > 0 and r["yardstick_jpeg_decode_ms"] > 0


def test_bench_paper_model_trains_and_caches(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GRASPBAG_CACHE_DIR", str(tmp_path))
    result = CliRunner().invoke(cli, ["bench", "paper-model", "--steps", "1", "--device", "cpu"])
    assert result.exit_code == 0, result.output
    from graspbag.model.checkpoint import load_checkpoint

    ckpt = load_checkpoint(tmp_path / "paper-synth-m10.pt")
    assert ckpt.config.hypotheses == 10 and ckpt.config.backbone == "resnet50" and ckpt.config.input_px == 256
    assert "trained 1 steps on synthetic data" in ckpt.provenance["label"]
    again = CliRunner().invoke(cli, ["bench", "paper-model", "--steps", "1", "--device", "cpu"])
    assert again.exit_code == 0 and "exists" in again.output


@bf16_kernels()
def test_bench_precision_json() -> None:
    result = CliRunner().invoke(
        cli, ["bench", "precision", "--json", "--generated-frames", "8", "--device", "cpu"]
    )
    assert result.exit_code == 0, result.output
    r = last_json(result.output)
    assert r["bench"] == "precision" and r["precision"] == "bf16"
    assert r["measured"] == ["fp32", "bf16"] and r["skipped"] == {}
    assert r["recording_frames"] == 12 and r["generated_recording_frames"] == 8
    # bf16 keeps the top hypothesis of almost every frame (broken weights or maps would keep few).
    for key in ("eval_agreement", "recording_agreement", "generated_recording_agreement"):
        assert r[key] >= 0.75, (key, r[key])


def test_models_are_chosen_by_name_and_listed() -> None:
    import json

    result = CliRunner().invoke(cli, ["models", "--json"])
    assert result.exit_code == 0, result.output
    rows = {r["name"]: r for r in json.loads(result.output)["models"]}
    assert set(rows) == {"demo", "cornell-sample", "cornell-sample-x4"} and rows["demo"]["default"] is True
    assert rows["demo"]["label"] == "synthetic-data demo weights, not for real robots"
    assert all("not for driving a robot" in rows[m]["label"] for m in ("cornell-sample", "cornell-sample-x4"))
    bad = CliRunner().invoke(cli, ["run", "--model", "no-such-model"])
    assert (
        bad.exit_code == 2
        and "shipped models, by name: demo, cornell-sample, cornell-sample-x4" in bad.output
    )


def test_a_bad_fold_is_a_usage_error(tmp_path) -> None:
    for fold in ("x", "7", "-1"):
        result = CliRunner().invoke(cli, ["evaluate", str(tmp_path), "--fold", fold])
        assert result.exit_code == 2 and "Traceback" not in result.output, (fold, result.output)


def test_bench_fleet_json() -> None:
    result = CliRunner().invoke(
        cli, ["bench", "fleet", "--json", "--no-ray", "--frames", "4", "--recordings", "2"]
    )
    assert result.exit_code == 0, result.output
    r = last_json(result.output)
    assert set(r["executors"]) == {"local-1", "processes-1", "processes-2"}
    assert all(e["frames"] == 8 for e in r["executors"].values())  # every frame, whichever executor
    assert set(r["copies_wall_s"]) == {"1", "2", "4", "8"}


@pytest.mark.parametrize(
    "args",
    [
        "bench model --input-px 64 --batch-size 1 --repeats 1 --warmup 0 --device cpu",
        "bench pipeline --frames 4 --batch-size 4 --repeats 1 --io-threads 1 --device cpu",
        "bench precision --generated-frames 0 --device cpu",
    ],
)
def test_benches_skip_a_precision_the_cpu_lacks(args: str, no_bf16: str) -> None:
    """On a CPU without bf16 convolutions a bench asked for bf16 says what it skipped and why, in text
    and JSON, names the CPU, and exits 0."""
    result = CliRunner().invoke(cli, [*args.split(), "--precision", "bf16", "--json"])
    assert result.exit_code == 0, result.output
    assert f"skipped bf16: {no_bf16}" in result.output
    r = last_json(result.output)
    assert r["measured"] == [] and r["skipped"] == {"bf16": no_bf16}
    assert r["machine"]["cpu_bf16"] is False and r["machine"]["cpu_capability"]


def test_bench_auto_precision_is_fp32_without_bf16(no_bf16: str) -> None:
    args = "bench model --json --input-px 64 --batch-size 1 --repeats 1 --warmup 0 --device cpu"
    r = last_json(CliRunner().invoke(cli, args.split()).output)
    assert r["precision"] == "fp32" and r["measured"] == ["fp32"] and r["skipped"] == {}
    assert r["machine"]["cpu"] == r["device_name"]


@pytest.mark.parametrize("command", ["run", "evaluate", "train"])
def test_bf16_on_a_cpu_without_it_is_a_usage_error(command: str, no_bf16: str, tmp_path: Path) -> None:
    """Before any model loads: exit 2, the CPU's capability named, the precisions it has listed."""
    from graspbag.datasets.fixtures import shipped_fixture

    paths = {
        "run": [str(shipped_fixture()), "-o", str(tmp_path / "out.mcap")],
        "evaluate": [str(tmp_path)],
        "train": [str(tmp_path), "-o", str(tmp_path / "m.pt")],
    }
    result = CliRunner().invoke(cli, [command, *paths[command], "--precision", "bf16", "--device", "cpu"])
    assert result.exit_code == 2, result.output
    assert "--precision bf16 is not available on cpu" in result.output
    assert no_bf16 in result.output and "this machine has: fp32" in result.output
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_bench_startup_times_cold_and_warm_processes() -> None:
    """One cold and one warm process of each kind; the probe's stages fit in its process's wall time."""
    result = CliRunner().invoke(cli, ["bench", "startup", "--warm", "1", "--json"])
    assert result.exit_code == 0, result.output
    r = last_json(result.output)
    assert [row["state"] for row in r["runs"]] == ["cold", "warm"]
    for row in r["runs"]:
        assert row["frames"] == 12  # every frame of the shipped fixture
        stages = row["import_s"] + row["model_load_s"] + row["first_frame_s"] + row["whole_recording_s"]
        assert stages < row["probe_process_s"]
    assert r["first_over_second"] == pytest.approx(r["first_run_s"] / r["second_run_s"], rel=1e-2)


def test_progress_in_a_log_is_a_line_every_few_seconds(capsys: pytest.CaptureFixture[str]) -> None:
    """Without a terminal (a log file, CI), run and train print a progress line every few seconds."""
    from graspbag.cli.options import ProgressLines

    now = [100.0]
    lines = ProgressLines("frames", every_s=5.0)
    lines.clock = lambda: now[0]
    for done, t in ((0, 100.0), (10, 102.0), (50, 105.0), (60, 106.0), (100, 110.0)):
        now[0] = t
        lines(done, 200, "epoch 1")
    err = capsys.readouterr().err.splitlines()
    assert err == ["frames 50/200 (10.0/s, ETA 15 s); epoch 1", "frames 100/200 (10.0/s, ETA 10 s); epoch 1"]


def test_evaluating_a_model_trained_on_every_image_says_to_use_whole(tmp_path, tiny_model) -> None:
    """A final model (fold -1, like cornell-sample) has no test fold of its own: evaluate without
    --fold says so and names --whole, rather than refusing fold -1 as a bad value."""
    from graspbag.model.checkpoint import load_checkpoint, save_checkpoint

    ckpt = load_checkpoint(tiny_model)
    final = save_checkpoint(tmp_path / "final.pt", ckpt.build(), {"split": "object", "fold": -1})
    data = tmp_path / "data"
    made = CliRunner().invoke(cli, ["synth", str(data), "--objects-per-class", "1", "--views", "1"])
    assert made.exit_code == 0, made.output
    result = CliRunner().invoke(cli, ["evaluate", str(data), "--model", str(final), "--device", "cpu"])
    assert result.exit_code == 2 and "trained on every image" in result.output and "--whole" in result.output
    whole = CliRunner().invoke(
        cli, ["evaluate", str(data), "--model", str(final), "--device", "cpu", "--whole"]
    )
    assert whole.exit_code == 0, whole.output
