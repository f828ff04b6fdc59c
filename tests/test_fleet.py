"""Many recordings: discovery by content, mirrored outputs, the manifest, resume, and the executors
(one process, worker processes, a local Ray cluster) giving the same hypotheses."""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner, Result
from graspbag.cli.main import cli

from graspbag.fleet.manifest import FleetConfig, Manifest, discover, plan
from graspbag.fleet.runner import run_fleet
from graspbag.run.cancel import Cancel
from graspbag.run.config import RunConfig
from graspbag.run.detector import DetectorSpec

pytestmark = pytest.mark.slow  #: model training / worker processes

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "fixtures"


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A week of mixed logs: bags, MCAPs, a bag directory, the same name in two folders, a damaged one,
    a graspbag output and a text file that must be ignored."""
    root = tmp_path_factory.mktemp("logs")
    (root / "mon").mkdir()
    (root / "tue" / "cell2").mkdir(parents=True)
    shutil.copy(FIXTURES / "ros1.bag", root / "mon" / "pick.bag")
    shutil.copytree(FIXTURES / "ros2_sqlite3", root / "mon" / "arm_bag")
    shutil.copy(FIXTURES / "foxglove_json.mcap", root / "mon" / "run1.mcap")
    shutil.copy(FIXTURES / "foxglove_protobuf.mcap", root / "tue" / "cell2" / "run1.mcap")
    (root / "tue" / "cut.mcap").write_bytes((FIXTURES / "foxglove_protobuf.mcap").read_bytes()[:150_000])
    (root / "tue" / "notes.txt").write_text("not a recording")
    shutil.copy(FIXTURES / "foxglove_json.mcap", root / "tue" / "old.graspbag.mcap")
    return root


def test_recordings_are_found_by_content(logs: Path, tmp_path: Path) -> None:
    found = discover([logs])
    assert [rel for _p, rel in found] == [
        "mon/arm_bag",
        "mon/pick.bag",
        "mon/run1.mcap",
        "tue/cell2/run1.mcap",
        "tue/cut.mcap",
    ]
    items = plan(found, tmp_path)
    assert [i.output.relative_to(tmp_path).as_posix() for i in items] == [
        "mon/arm_bag.graspbag.mcap",
        "mon/pick.graspbag.mcap",
        "mon/run1.graspbag.mcap",
        "tue/cell2/run1.graspbag.mcap",
        "tue/cut.graspbag.mcap",
    ]
    listed = tmp_path / "list.txt"
    listed.write_text(f"# two of them\n{logs / 'mon' / 'pick.bag'}\n{logs / 'mon' / 'arm_bag'}\n")
    assert [rel for _p, rel in discover([], listed)] == ["arm_bag", "pick.bag"]
    same_stem = tmp_path / "same"
    same_stem.mkdir()
    shutil.copy(FIXTURES / "ros1.bag", same_stem / "x.bag")
    shutil.copy(FIXTURES / "foxglove_json.mcap", same_stem / "x.mcap")
    names = sorted(i.output.name for i in plan(discover([same_stem]), tmp_path))
    assert names == ["x.bag.graspbag.mcap", "x.mcap.graspbag.mcap"]  # no collision


def fleet_run(inputs: list[str], out: Path, model: Path, *extra: str) -> Result:
    return CliRunner().invoke(
        cli, ["run", *inputs, "-o", str(out), "--model", str(model), "--device", "cpu", *extra]
    )


def _hypotheses(path: Path) -> list[Any]:
    from graspbag.io.outputs import HYPOTHESES, records

    return [(topic, r["hypotheses"]) for topic, _, r in records(path, HYPOTHESES)]


def test_a_directory_becomes_one_output_per_recording(logs: Path, tmp_path: Path, tiny_model: Path) -> None:
    out = tmp_path / "out"
    result = CliRunner().invoke(
        cli, ["run", str(logs), "-o", str(out), "--model", str(tiny_model), "--device", "cpu"]
    )
    assert result.exit_code == 3, result.output  # one damaged recording; the others all ran
    manifest = json.loads((out / "fleet.json").read_text())
    by = {e["recording"]: e for e in manifest["recordings"]}
    assert {k: e["status"] for k, e in by.items()} == {
        "mon/arm_bag": "ok",
        "mon/pick": "ok",
        "mon/run1": "ok",
        "tue/cell2/run1": "ok",
        "tue/cut": "damaged",
    }
    assert all(Path(e["output"]).exists() for e in by.values() if e["status"] == "ok")
    assert "truncated" in by["tue/cut"]["error"]
    assert all(e["fingerprint"] and e["size"] > 0 for e in by.values())
    report = (out / "fleet.md").read_text()
    assert (
        "| tue/cut | damaged |" in report
        and "no grasp" in report
        and (out / "fleet.png").stat().st_size > 1000
    )
    assert by["mon/pick"]["frames_in"] == by["mon/pick"]["frames_ok"] == 12


def test_resume_processes_only_what_was_left(logs: Path, tmp_path: Path, tiny_model: Path) -> None:
    out = tmp_path / "out"
    items = plan(discover([logs]), out)
    template = RunConfig(items[0].input, items[0].output, checkpoint=tiny_model, device="cpu")
    spec = DetectorSpec.of(template)
    cancel = Cancel()
    first = run_fleet(
        items,
        template,
        spec,
        FleetConfig(out),
        cancel,
        lambda e, done, total: cancel.cancel() if done == 2 else None,
    )
    assert first.exit_code == 4
    statuses = [e["status"] for e in first.entries]
    assert statuses[:2] == ["ok", "ok"] and set(statuses[2:]) == {"interrupted"}
    ran: list[str] = []

    def resume() -> Any:
        ran.clear()
        return run_fleet(
            items,
            replace(template, force=True),
            spec,
            FleetConfig(out, resume=True),
            None,
            lambda e, d, t: ran.append(e["recording"]),
        )

    again = resume()
    assert ran == [i.rel for i in items[2:]]
    assert [e["status"] for e in again.entries][:2] == ["skipped", "skipped"]
    assert Manifest.load(out).entries["mon/arm_bag"]["previous_status"] == "ok"
    # A changed recording is done again.
    changed = logs / "mon" / "pick.bag"
    os.utime(changed, (1, 1))
    resume()
    assert "mon/pick" not in ran  # mtime alone changed, the content fingerprint did not
    data = bytearray(changed.read_bytes())
    data[-10] ^= 1
    (logs / "mon" / "pick.bag").write_bytes(bytes(data))
    resume()
    assert "mon/pick" in ran
    shutil.copy(FIXTURES / "ros1.bag", changed)


@pytest.fixture(scope="module")
def one_worker(logs: Path, tmp_path_factory: pytest.TempPathFactory, tiny_model: Path) -> Path:
    out = tmp_path_factory.mktemp("w1") / "out"
    result = fleet_run([str(logs / "mon")], out, tiny_model, "--precision", "fp32")
    assert result.exit_code == 0, result.output
    return out


def _same_outputs(a: Path, b: Path) -> None:
    ma, mb = (json.loads((d / "fleet.json").read_text())["recordings"] for d in (a, b))
    assert [(e["recording"], e["status"], e["frames_ok"]) for e in ma] == [
        (e["recording"], e["status"], e["frames_ok"]) for e in mb
    ]
    for e in ma:
        rel = Path(e["output"]).relative_to(a)
        assert _hypotheses(a / rel) == _hypotheses(b / rel), rel


def test_two_worker_processes_give_the_same_hypotheses(
    logs: Path, one_worker: Path, tmp_path: Path, tiny_model: Path
) -> None:
    out = tmp_path / "out"
    result = fleet_run([str(logs / "mon")], out, tiny_model, "--precision", "fp32", "--workers", "2")
    assert result.exit_code == 0, result.output
    _same_outputs(one_worker, out)
    pids = {e["worker_pid"] for e in json.loads((out / "fleet.json").read_text())["recordings"]}
    assert os.getpid() not in pids


@pytest.mark.parametrize("kill", ["pick", "pick:arm_bag"], ids=["at-start", "while-another-writes"])
def test_a_worker_killed_mid_recording_is_reported_not_lost(
    logs: Path, tmp_path: Path, tiny_model: Path, monkeypatch: pytest.MonkeyPatch, kill: str
) -> None:
    # while-another-writes: the broken pool stops arm_bag's worker mid-output (marked incomplete);
    # the rerun alone must replace that output, not refuse it as existing.
    from graspbag.fleet import worker
    from tests.fleet_killer import killing_task

    monkeypatch.setenv("GRASPBAG_TEST_KILL_WORKER_ON", kill)
    monkeypatch.setattr(worker, "worker_task", killing_task)
    out = tmp_path / "out"
    out.mkdir()
    (out / ".pick.graspbag.mcap.x1y2.part").write_bytes(b"\x89MCAP0\r\n")  # as a killed writer leaves it
    result = fleet_run([str(logs / "mon")], out, tiny_model, "--workers", "2")
    assert result.exit_code == 3, result.output
    by = {e["recording"]: e for e in json.loads((out / "fleet.json").read_text())["recordings"]}
    assert by["pick"]["status"] == "failed" and "died" in by["pick"]["error"]
    assert by["arm_bag"]["status"] == by["run1"]["status"] == "ok", by  # the others were retried or ran
    assert not list(out.glob(".*.part"))


@pytest.mark.parametrize("breaks_at", [2, 1], ids=["with-one-in-flight", "with-none-in-flight"])
def test_a_pool_that_breaks_between_waits_loses_nothing(
    logs: Path, tmp_path: Path, tiny_model: Path, monkeypatch: pytest.MonkeyPatch, breaks_at: int
) -> None:
    """A worker can die after the last wait and before the next submit: submitting then raises, the pool
    being broken. The recording not yet submitted goes to the next pool (or alone, when nothing was in
    flight to blame); nothing is lost. The pool runs its tasks in this process, in turn."""
    import concurrent.futures as cf
    from concurrent.futures.process import BrokenProcessPool

    from graspbag.fleet import worker as fleet
    from graspbag.run.detector import Detector

    pools: list[Any] = []

    class BreaksOnce:
        def __init__(
            self, n: int, mp_context: Any = None, initializer: Any = None, initargs: Any = ()
        ) -> None:
            monkeypatch.setattr(fleet, "DETECTOR", Detector(*initargs))
            self.submitted = 0
            pools.append(self)

        def submit(self, fn: Any, *args: Any) -> cf.Future[Any]:
            self.submitted += 1
            if len(pools) == 1 and self.submitted == breaks_at:
                raise BrokenProcessPool("A child process terminated abruptly")
            done: cf.Future[Any] = cf.Future()
            done.set_result(fn(*args))
            return done

        def __enter__(self) -> BreaksOnce:
            return self

        def __exit__(self, *exc: object) -> None:
            return None

    monkeypatch.setattr(cf, "ProcessPoolExecutor", BreaksOnce)
    out = tmp_path / "out"
    result = fleet_run([str(logs / "mon")], out, tiny_model, "--workers", "2")
    assert result.exit_code == 0, result.output
    by = {e["recording"]: e for e in json.loads((out / "fleet.json").read_text())["recordings"]}
    assert sorted(by) == ["arm_bag", "pick", "run1"] and all(e["status"] == "ok" for e in by.values()), by
    assert len(pools) >= 2  # the broken pool was replaced


def test_a_local_ray_cluster_gives_the_same_hypotheses(
    logs: Path, one_worker: Path, tmp_path: Path, tiny_model: Path
) -> None:
    if os.environ.get("CI"):
        import ray
    else:
        pytest.importorskip("ray", reason="Ray is the optional extra: pip install -e '.[ray]'")
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        out = tmp_path / "out"
        result = fleet_run(
            [str(logs / "mon"), str(logs / "tue" / "cut.mcap")],
            out,
            tiny_model,
            "--precision",
            "fp32",
            "--ray",
            "--workers",
            "2",
        )
    finally:
        ray.shutdown()
    assert result.exit_code == 3, result.output  # the damaged recording
    entries = {e["recording"]: e for e in json.loads((out / "fleet.json").read_text())["recordings"]}
    assert entries["cut"]["status"] == "damaged"
    for name in ("arm_bag", "pick", "run1"):
        assert entries[name]["status"] == "ok"
        assert _hypotheses(out / f"{name}.graspbag.mcap") == _hypotheses(one_worker / f"{name}.graspbag.mcap")


@pytest.mark.parametrize("executor", ["local", "processes", "ray"])
def test_the_ensemble_runs_through_every_executor(
    logs: Path, tmp_path: Path, tiny_model: Path, executor: str
) -> None:
    """--tta reaches the detector wherever it is built: the same M x N hypotheses from each executor."""
    flags = {"local": [], "processes": ["--workers", "2"], "ray": ["--ray", "--workers", "2"]}[executor]
    if executor == "ray":
        if not os.environ.get("CI"):
            pytest.importorskip("ray", reason="Ray is the optional extra: pip install -e '.[ray]'")
        import ray

        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        out = tmp_path / executor
        result = fleet_run([str(logs / "mon")], out, tiny_model, "--precision", "fp32", "--tta", "2", *flags)
    finally:
        if executor == "ray":
            ray.shutdown()
    assert result.exit_code == 0, result.output
    for name in ("arm_bag", "pick", "run1"):
        frames = _hypotheses(out / f"{name}.graspbag.mcap")
        assert frames and all(len(hyps) == 2 * 3 for _, hyps in frames), name
        assert {h["transform"] for _, hyps in frames for h in hyps} == {"identity", "mirror"}
    if executor != "local":  # the same outputs as in this process
        local = tmp_path / "here"
        assert (
            fleet_run([str(logs / "mon")], local, tiny_model, "--precision", "fp32", "--tta", "2").exit_code
            == 0
        )
        for name in ("arm_bag", "pick", "run1"):
            rel = Path(f"{name}.graspbag.mcap")
            assert _hypotheses(out / rel) == _hypotheses(local / rel), name


def test_sigterm_stops_a_fleet_of_worker_processes(tmp_path: Path, tiny_model: Path) -> None:
    """The parent passes a SIGTERM on to its workers: they finish their outputs marked incomplete."""
    import signal
    import subprocess
    import sys
    import time

    from tests import hostile

    (tmp_path / "in").mkdir()
    for k in range(4):
        hostile.raw_frames_mcap(tmp_path / "in" / f"r{k}.mcap", 300)
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "graspbag.cli.main",
        "run",
        str(tmp_path / "in"),
        "-o",
        str(out),
        "--model",
        str(tiny_model),
        "--device",
        "cpu",
        "--workers",
        "2",
        "--batch-size",
        "1",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 90
    while not list(out.glob(".r*.part")):
        assert proc.poll() is None and time.time() < deadline, "the fleet ended before it started writing"
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    output, _ = proc.communicate(timeout=90)
    assert proc.returncode == 4, output
    entries = json.loads((out / "fleet.json").read_text())["recordings"]
    assert {e["status"] for e in entries} == {"interrupted"}
    assert not list(out.glob("*.part")) and "Traceback" not in output
    # A recording that was writing has its (valid, incomplete) output; one cancelled before its output
    # existed has none, and one never started says so.
    finished = [e for e in entries if e.get("output")]
    assert finished and all(Path(e["output"]).exists() for e in finished)
