"""The one golden oracle of ``graspbag run``: every hypothesis it writes for every fixture and 24 bench
frames, to full precision (``tests/data/writer_reference.json``; checked by
``tests/test_writer_reference.py``).

The committed baselines ``fixtures/baselines/*.json`` (the CI gate's example, in ``graspbag compare``'s
format: top-1 per frame, rounded, with the run's metadata) are derived from the same runs, and the suite
checks that they are the reference's top-1. ``python -m tests.writer_reference`` rewrites the reference
and ``bash fixtures/make_baselines.sh`` the baselines from the code checked out (the same runs: demo
model, fp32, CPU): do both, and only when the outputs change on purpose (a new model, a changed
ranking), and say so in the commit.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "tests" / "data" / "writer_reference.json"
BASELINES = ROOT / "fixtures" / "baselines"
FIXTURES = ("ros1.bag", "ros2_sqlite3", "ros2_mcap", "foxglove_protobuf.mcap", "foxglove_json.mcap")
SYNTHETIC = "bench-synthetic-24"  #: also the first 24 frames of ``graspbag bench pipeline``'s recording
#: demo model, fp32 on the CPU (every CPU computes it the same way), JPEG decoded at full size (the
#: oracle predates the reduced decode, which the 640x480 bench frames would get), defaults otherwise
RUN_ARGS = ("--model", "demo", "--precision", "fp32", "--device", "cpu", "--force", "--full-decode")


def hypotheses_of(output: Path) -> dict[str, list[list[Any]]]:
    """Per hypotheses topic, one row per frame: the stamp, then every hypothesis best first as
    ``[index, rank, valid-or-reason, x, y, theta, h, w, template, nll, peak]``."""
    from graspbag.io.outputs import HYPOTHESES, records

    topics: dict[str, list[list[Any]]] = {}
    for topic, _, record in records(output, HYPOTHESES):
        row: list[Any] = [record["stamp_ns"]]
        for h in record["hypotheses"]:
            g = h.get("grasp", {})
            row.append(
                [h["index"], h["rank"], h.get("reason", "valid")]
                + [g.get(k) for k in ("x_px", "y_px", "theta_rad", "h_px", "w_px")]
                + [h.get("template"), h.get("nll"), h["peak"]]
            )
        topics.setdefault(topic, []).append(row)
    return topics


def run_fixture(name: str, out_dir: Path, *extra: str) -> Path:
    from click.testing import CliRunner
    from graspbag.cli.main import cli

    from graspbag.bench.common import synthetic_recording

    if name == SYNTHETIC:
        source = synthetic_recording(out_dir / "synthetic.mcap", int(name.rsplit("-", 1)[1]))
    else:
        source = ROOT / "fixtures" / name
    output = out_dir / f"{Path(name).stem}.graspbag.mcap"
    result = CliRunner().invoke(cli, ["run", str(source), "-o", str(output), *RUN_ARGS, *extra])
    if result.exit_code != 0:
        raise RuntimeError(f"graspbag run {name} failed ({result.exit_code}): {result.output}")
    return output


def baseline_path(fixture: str) -> Path:
    """The committed baseline of a fixture (``ros1.bag`` → ``fixtures/baselines/ros1.json``)."""
    return BASELINES / f"{Path(fixture).stem}.json"


def main() -> int:
    reference: dict[str, Any] = {"run_args": list(RUN_ARGS), "fixtures": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for name in (*FIXTURES, SYNTHETIC):
            reference["fixtures"][name] = hypotheses_of(run_fixture(name, Path(tmp)))
    REFERENCE.parent.mkdir(exist_ok=True)
    REFERENCE.write_text(json.dumps(reference, separators=(",", ":")) + "\n")
    print(f"wrote {REFERENCE} ({REFERENCE.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
