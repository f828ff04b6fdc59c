"""``graspbag bench startup``: a first ``graspbag run`` against a second, cold and warm processes,
and where a process's time goes before the first frame."""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

#: What one process of ``graspbag bench startup`` times: the imports (torch included), the model made
#: ready (loaded, packed for the engine, the kernels' library loaded), the first frame of the recording
#: (decoded, cropped, forward pass, ranking), then the whole recording through ``run``; one JSON line.
_STARTUP_PROBE = r"""
import json, sys, time
t0 = time.perf_counter()
from pathlib import Path
from graspbag.io.images import to_frame
from graspbag.io.recordings import open_recording
from graspbag.model.inference import prepare
from graspbag.run.detector import Detector, DetectorSpec
from graspbag.run.config import RunConfig
from graspbag.run.inputs import image_topics
from graspbag.run.pipeline import run
from graspbag.model.config import Precision
from graspbag.model.inference import Engine
t1 = time.perf_counter()
recording, out, model = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3]) if sys.argv[3] else None
engine, precision = Engine(sys.argv[4]), Precision(sys.argv[5]) if sys.argv[5] != "auto" else None
detector = Detector(DetectorSpec(model, device="cpu", precision=precision, engine=engine))
t2 = time.perf_counter()
with open_recording(recording) as rec:
    m = next(iter(rec.messages(image_topics(rec, ())[:1])))
    frame = to_frame(m, rec.deserialise(m))
prepared = prepare(frame.rgb, detector.pre)
detector.predictor.predict([prepared])
t3 = time.perf_counter()
summary = run(RunConfig(recording, out, checkpoint=model, device="cpu", force=True, engine=engine,
                        precision=precision))
t4 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "model_load_s": t2 - t1, "first_frame_s": t3 - t2,
                  "whole_recording_s": t4 - t3, "frames": summary.frames_ok}))
"""


def _timed_process(args: list[str], env: dict[str, str]) -> tuple[float, str]:
    import subprocess
    import sys

    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, check=False)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(args[:3])} failed ({done.returncode}): {done.stderr[-2000:]}")
    return wall, done.stdout


def bench_startup(
    recording: str | Path | None = None,
    model: str | Path | None = None,
    warm: int = 2,
    engine: str = "fused",
    precision: str = "auto",
) -> dict[str, Any]:
    """How long graspbag takes to start, in fresh processes: ``graspbag run`` on a recording (the shipped
    fixture) and a probe of its stages (imports, model load, first frame, the whole recording), first
    *cold* — every cache a run could write (numba's, torch inductor's, graspbag's own with OpenVINO's
    converted and compiled networks, ``XDG_CACHE_HOME``) in new empty directories, as on a fresh install or CI runner — then ``warm`` times with those caches
    as the cold run left them. The ratio first / second ``graspbag run`` is what a user waits for."""
    import tempfile

    from graspbag.datasets.fixtures import shipped_fixture
    from graspbag.model.precision import machine

    source = Path(recording) if recording else shipped_fixture()
    with tempfile.TemporaryDirectory(prefix="graspbag-startup-") as tmp:
        caches = Path(tmp) / "caches"
        env = {
            **os.environ,
            "NUMBA_CACHE_DIR": str(caches / "numba"),
            "TORCHINDUCTOR_CACHE_DIR": str(caches / "inductor"),
            "XDG_CACHE_HOME": str(caches / "xdg"),
            "GRASPBAG_CACHE_DIR": str(caches / "graspbag"),
        }
        out = str(Path(tmp) / "out.mcap")
        cli = ["-m", "graspbag.cli.main", "run", str(source), "-o", out, "--force", "--device", "cpu",
               "--engine", engine, "--precision", precision]  # fmt: skip
        if model:
            cli += ["--model", str(model)]
        probe = ["-c", _STARTUP_PROBE, str(source), out, str(model or ""), engine, precision]
        rows: list[dict[str, Any]] = []
        for i in range(1 + warm):  # cold first: the caches are empty only then
            run_s, _ = _timed_process(cli, env)
            probe_s, text = _timed_process(probe, env)
            rows.append({"state": "cold" if i == 0 else "warm", "graspbag_run_s": round(run_s, 3),
                         "probe_process_s": round(probe_s, 3),
                         **{k: round(v, 3) if isinstance(v, float) else v for k, v in json.loads(text.splitlines()[-1]).items()}})  # fmt: skip
    warm_runs = [r["graspbag_run_s"] for r in rows[1:]]
    second = float(np.median(warm_runs)) if warm_runs else math.nan
    return {
        "bench": "startup",
        "recording": str(source),
        "model": str(model or "demo"),
        "engine": engine,
        "precision": precision,
        "machine": machine(),
        "runs": rows,
        "first_run_s": rows[0]["graspbag_run_s"],
        "second_run_s": round(second, 3),
        "first_over_second": round(rows[0]["graspbag_run_s"] / second, 3) if warm_runs else None,
    }
