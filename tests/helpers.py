"""What the test modules share: paths, the CLI, one ``graspbag run``, the viewer check (the Node restatement
of Lichtblick's decoding), the channels of an MCAP, and the bf16 skip marker. No torch at import: the
pure-numpy tests import this module too."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner, Result

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "fixtures"
CHECKER = ROOT / "tests" / "foxglove" / "check.mjs"


def invoke(*args: str | Path) -> Result:
    """``graspbag ARGS`` in this process; an exception the CLI does not handle fails the test."""
    from graspbag.cli.main import cli

    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


def graspbag_run(inp: Path, out: Path, model: Path | str, *extra: str) -> tuple[Result, dict[str, Any]]:
    """``graspbag run INP -o OUT --model MODEL`` on the CPU, four frames a batch; the result and the
    summary it wrote (empty when it wrote none)."""
    summary = out.with_suffix(".summary.json")
    result = invoke(
        "run", inp, "-o", out, "--model", model, "--device", "cpu", "--batch-size", "4",
        "--summary-json", summary, *extra,
    )  # fmt: skip
    return result, json.loads(summary.read_text()) if summary.exists() else {}


def evaluate_fold(data: Path, model: Path, out: Path, *extra: str) -> dict[str, Any]:
    """``graspbag evaluate DATA --model MODEL --whole`` on the CPU; the one fold of its JSON report."""
    result = invoke("evaluate", data, "--model", model, "--whole", "--device", "cpu", "--json", out, *extra)
    assert result.exit_code == 0, result.output
    fold: dict[str, Any] = json.loads(out.read_text())["folds"][0]
    return fold


def require_viewer() -> None:
    """Skips (fails on CI) when Node or the viewer's packages are missing."""
    if shutil.which("node") is None or not (CHECKER.parent / "node_modules" / "@mcap" / "core").is_dir():
        if os.environ.get("CI"):
            pytest.fail("CI must install the Node packages (npm ci --prefix tests/foxglove)")
        pytest.skip("node or tests/foxglove/node_modules missing: run npm ci --prefix tests/foxglove")


def viewer_process(*args: str | Path, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """The viewer check's process, whatever its exit status."""
    require_viewer()
    return subprocess.run(
        ["node", str(CHECKER), *map(str, args)], capture_output=True, text=True, timeout=timeout
    )


def viewer(*args: str | Path) -> list[dict[str, Any]]:
    """The viewer check's reports (one JSON line per file); it must succeed."""
    done = viewer_process(*args)
    assert done.returncode == 0, done.stdout + done.stderr
    return [json.loads(line) for line in done.stdout.splitlines()]


def channels_of(path: Path) -> list[tuple[str, str, str]]:
    """(topic, schema name, message encoding) of every channel in an MCAP's summary, sorted."""
    from mcap.reader import make_reader

    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return sorted(
        (c.topic, summary.schemas[c.schema_id].name, c.message_encoding) for c in summary.channels.values()
    )


def bf16_kernels() -> pytest.MarkDecorator:
    """Skips a test that needs bf16 convolution kernels on a CPU without them, saying why."""
    from graspbag.model.precision import cpu_bf16

    found = cpu_bf16()
    return pytest.mark.skipif(not found.ok, reason=f"needs bf16 convolutions: {found.reason}")


def tree_digest(root: Path) -> str:
    """One hash of a directory's file names and bytes (a generated dataset, byte for byte)."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()
