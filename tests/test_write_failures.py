"""A write that fails (disk full, quota, file too large, I/O error) ends as one line naming the file,
exit 1, no traceback and no ``.part`` left; a fleet stops taking recordings and stays resumable.

Real limits where the machine allows them (a subprocess under RLIMIT_FSIZE; a small tmpfs as root), and
an injected ENOSPC at every write site."""

from __future__ import annotations

import errno
import hashlib
import importlib.util
import io
import json
import os
import resource
import shutil
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from click.testing import CliRunner
from graspbag.cli.main import cli

from graspbag.datasets.fixtures import shipped_fixture

FIXTURE = shipped_fixture()


def _leftovers(*dirs: Path) -> list[Path]:
    return [p for d in dirs if d.exists() for p in d.rglob("*") if p.name.endswith(".part")]


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _one_line_error(stderr: str, path: Path, code: str) -> None:
    assert "Traceback" not in stderr, stderr
    errors = [line for line in stderr.splitlines() if line.startswith("graspbag: error:")]
    assert len(errors) == 1, stderr
    assert str(path) in errors[0] and f"({code})" in errors[0], errors[0]


class _FullFile(io.FileIO):
    """A file on a disk with no space left: every write fails as the kernel's would."""

    def write(self, b: object) -> int:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


@pytest.fixture
def full_disk_for(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[str]]:
    """Files whose path contains one of the returned list's names get no space (the temporary
    ``.NAME.*.part`` files graspbag writes carry the target's name)."""
    names: list[str] = []
    real_fdopen = os.fdopen

    def fdopen(fd: int, mode: str = "r", *args: object, **kwargs: object) -> object:
        path = os.readlink(f"/proc/self/fd/{fd}")
        if "w" in mode and any(name in Path(path).name for name in names):
            return io.BufferedWriter(_FullFile(fd, "wb"))
        return real_fdopen(fd, mode, *args, **kwargs)  # type: ignore[call-overload]

    monkeypatch.setattr(os, "fdopen", fdopen)
    yield names


@pytest.fixture(scope="module")
def output(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("run") / "out.mcap"
    result = CliRunner().invoke(cli, ["run", str(FIXTURE), "-o", str(out), "--copy-input"])
    assert result.exit_code == 0, result.output
    return out


TWO = [str(FIXTURE), str(FIXTURE.with_name("foxglove_json.mcap"))]
DEMO = Path(__file__).resolve().parents[1] / "graspbag" / "model" / "shipped" / "demo.pt"


@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from graspbag.datasets.synth import SynthConfig, generate

    made = generate(tmp_path_factory.mktemp("synth") / "d", SynthConfig(objects_per_class=1, views=1, seed=3))
    return Path(made.root)


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc/self/fd to name open files")
@pytest.mark.parametrize(
    ("target", "args"),
    [
        ("out.mcap", ["run", str(FIXTURE), "-o", "{d}/out.mcap"]),
        ("s.json", ["run", str(FIXTURE), "-o", "{d}/out.mcap", "--summary-json", "{d}/s.json"]),
        ("l.json", ["run", str(FIXTURE), "-o", "{d}/out.mcap", "--layout", "{d}/l.json"]),
        ("l.json", ["layout", "{out}", "-o", "{d}/l.json"]),
        ("b.json", ["baseline", "{out}", "-o", "{d}/b.json"]),
        ("c.json", ["compare", "{out}", "{out}", "--json", "{d}/c.json"]),
        ("c.md", ["compare", "{out}", "{out}", "--markdown", "{d}/c.md"]),
        ("p.png", ["preview", "{out}", "-o", "{d}/p.png"]),
        ("fleet/fleet.json", ["run", *TWO, "-o", "{d}/fleet"]),
        ("fleet/fleet.md", ["run", *TWO, "-o", "{d}/fleet"]),
        ("fleet/foxglove_json.graspbag.mcap", ["run", *TWO, "-o", "{d}/fleet"]),
        ("m.pt", ["export", str(DEMO), "-o", "{d}/m.pt"]),
        pytest.param(
            "m.onnx",
            ["export", str(DEMO), "--onnx", "-o", "{d}/m.onnx"],
            marks=pytest.mark.skipif(
                importlib.util.find_spec("onnx") is None and not os.environ.get("CI"),
                reason="the onnx extra: pip install -e '.[onnx]'",
            ),
        ),
        pytest.param(
            "m-int8.pt",
            [
                "export",
                str(DEMO),
                "-o",
                "{d}/m-int8.pt",
                "--int8",
                "--calibrate",
                str(FIXTURE),
                "--calibration-images",
                "2",
            ],
            marks=pytest.mark.skipif(
                importlib.util.find_spec("nncf") is None and not os.environ.get("CI"),
                reason="the openvino extra: pip install -e '.[openvino]'",
            ),
        ),
        ("e.json", ["evaluate", "{synth}", "--whole", "--json", "{d}/e.json"]),
        ("e.md", ["evaluate", "{synth}", "--whole", "--markdown", "{d}/e.md"]),
    ],
)
def test_no_space_at_each_write_site(
    target: str, args: list[str], tmp_path: Path, output: Path, synth: Path, full_disk_for: list[str]
) -> None:
    full_disk_for.append(Path(target).name)
    before = _digest(FIXTURE)
    result = CliRunner().invoke(cli, [a.format(d=tmp_path, out=output, synth=synth) for a in args])
    assert result.exit_code == 1, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    _one_line_error(result.output, tmp_path / target, "ENOSPC")
    assert not (tmp_path / target).exists() and _leftovers(tmp_path, output.parent) == []
    assert _digest(FIXTURE) == before


def test_a_failed_manifest_write_keeps_the_last_good_one_and_resume_finishes(
    tmp_path: Path, full_disk_for: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    inputs = tmp_path / "in"
    inputs.mkdir()
    for name in ("a", "b", "c"):
        shutil.copy(FIXTURE, inputs / f"{name}.mcap")
    out = tmp_path / "out"
    from graspbag.fleet import manifest as fleet

    real_write = fleet.Manifest.write
    writes = [0]

    def write_then_fill(self: fleet.Manifest) -> None:  # the disk fills after the first recording
        writes[0] += 1
        if writes[0] == 2:
            full_disk_for.append("fleet.json")
        real_write(self)

    monkeypatch.setattr(fleet.Manifest, "write", write_then_fill)
    result = CliRunner().invoke(cli, ["run", str(inputs), "-o", str(out)])
    assert result.exit_code == 1, result.output
    _one_line_error(result.output, out / "fleet.json", "ENOSPC")
    doc = json.loads((out / "fleet.json").read_text())  # the manifest of before the first recording
    assert [e["error"] for e in doc["recordings"]] == ["not started"] * 3
    assert (out / "a.graspbag.mcap").exists() and not (out / "b.graspbag.mcap").exists()
    assert _leftovers(out) == []
    full_disk_for.clear()
    again = CliRunner().invoke(cli, ["run", str(inputs), "-o", str(out), "--resume"])
    assert again.exit_code == 0, again.output
    doc = json.loads((out / "fleet.json").read_text())
    assert [e["status"] for e in doc["recordings"]] == ["ok"] * 3


def _limited(limit: int) -> None:
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))


@pytest.mark.parametrize("limit", [4096, 150_000])
def test_file_too_large_under_rlimit_fsize(tmp_path: Path, limit: int) -> None:
    """A real kernel limit: every write past ``limit`` bytes fails with EFBIG (Python ignores SIGXFSZ).
    4 kB fails while the MCAP header and metadata are written, 150 kB in the middle of the frames."""
    before = _digest(FIXTURE)
    out = tmp_path / "out.mcap"
    cmd = [sys.executable, "-m", "graspbag.cli.main", "run", str(FIXTURE), "-o", str(out)]
    done = subprocess.run(
        cmd, capture_output=True, text=True, timeout=300, preexec_fn=lambda: _limited(limit), check=False
    )
    assert done.returncode == 1, done.stderr
    _one_line_error(done.stderr, out, "EFBIG")
    assert not out.exists() and _leftovers(tmp_path) == []
    assert _digest(FIXTURE) == before


@pytest.fixture
def small_tmpfs(tmp_path: Path) -> Iterator[Path]:
    """A 200 kB tmpfs (root only): a disk that really fills up."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a small tmpfs needs root and mount(8)")
    mnt = tmp_path / f"small-{uuid.uuid4().hex[:6]}"
    mnt.mkdir()
    made = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=200k", "tmpfs", str(mnt)], capture_output=True, text=True
    )
    if made.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {made.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _graspbag(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "graspbag.cli.main", *args], capture_output=True, text=True, timeout=300
    )


def test_a_full_tmpfs_for_a_run_and_a_fleet(small_tmpfs: Path, tmp_path: Path) -> None:
    out = small_tmpfs / "out.mcap"
    done = _graspbag("run", str(FIXTURE), "-o", str(out))
    assert done.returncode == 1, done.stderr
    _one_line_error(done.stderr, out, "ENOSPC")
    assert list(small_tmpfs.iterdir()) == []  # the .part is gone: the disk is free again

    inputs = tmp_path / "in"
    inputs.mkdir()
    for name in ("a", "b", "c"):
        shutil.copy(FIXTURE, inputs / f"{name}.mcap")
    fleet = small_tmpfs / "fleet"
    done = _graspbag("run", str(inputs), "-o", str(fleet))
    assert done.returncode == 1, done.stderr
    assert "Traceback" not in done.stderr
    assert "the output file system is full" in done.stderr and "--resume" in done.stderr
    doc = json.loads((fleet / "fleet.json").read_text())
    status = {e["recording"]: (e["status"], e["error"]) for e in doc["recordings"]}
    assert status["a"][0] == "failed" and "(ENOSPC)" in status["a"][1]
    assert all(s == "interrupted" and e.startswith("not started: ") for s, e in (status["b"], status["c"]))
    assert _leftovers(fleet) == []

    subprocess.run(["mount", "-o", "remount,size=4m", str(small_tmpfs)], check=True)
    done = _graspbag("run", str(inputs), "-o", str(fleet), "--resume")
    assert done.returncode == 0, done.stderr
    doc = json.loads((fleet / "fleet.json").read_text())
    assert [e["status"] for e in doc["recordings"]] == ["ok"] * 3
