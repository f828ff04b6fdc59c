"""``graspbag bench fleet``: the fleet executors (one process, worker processes, Ray) on the same
recordings."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from graspbag.bench.common import machine, synthetic_recording


def bench_fleet(
    model: str | Path | None = None,
    frames: int = 48,
    recordings: int = 4,
    copies: tuple[int, ...] = (1, 2, 4, 8),
    ray: bool = True,
    scratch: Path | None = None,
) -> dict[str, Any]:
    """The same fleet (``recordings`` synthetic 640x480 recordings of ``frames`` frames) through each
    executor, and 1, 2, 4, 8 copies of one recording through one process: frames/s, the fixed cost of
    each executor (start-up, one model load per worker), and whether the cost grows linearly with frames."""
    import shutil
    import tempfile
    from dataclasses import replace

    from graspbag.fleet.manifest import FleetConfig, discover, plan
    from graspbag.fleet.runner import run_fleet
    from graspbag.model.precision import cpu_model
    from graspbag.run.cancel import Cancel
    from graspbag.run.config import RunConfig
    from graspbag.run.detector import Detector, DetectorSpec

    root = Path(tempfile.mkdtemp(prefix="graspbag-bench-fleet-", dir=scratch))
    try:
        src = root / "in"
        src.mkdir()
        one = synthetic_recording(src / "r0.mcap", frames)
        for k in range(1, recordings):
            shutil.copy(one, src / f"r{k}.mcap")
        found = discover([src])
        template = RunConfig(
            found[0][0], root / "x.mcap", checkpoint=Path(model) if model else None, device="cpu"
        )
        spec = DetectorSpec.of(template)
        t0 = time.perf_counter()
        Detector(spec)
        load_s = time.perf_counter() - t0
        executors: dict[str, Any] = {}
        runs = [("local", 1), ("processes", 1), ("processes", 2)] + ([("ray", 2)] if ray else [])
        for executor, workers in runs:
            name = f"{executor}-{workers}"
            out = root / name
            items = plan(found, out)
            t0 = time.perf_counter()
            summary = run_fleet(
                items, template, spec, FleetConfig(out, executor=executor, workers=workers), Cancel()
            )
            wall = time.perf_counter() - t0
            total = sum(int(e.get("frames_ok") or 0) for e in summary.entries)
            busy = sum(float(e.get("wall_s") or 0) for e in summary.entries)
            executors[name] = {
                "wall_s": round(wall, 2),
                "frames": total,
                "frames_per_s": round(total / wall, 2),
                "recording_wall_s_sum": round(busy, 2),
                # what the executor adds on top of the recordings' own time (start-up, model loads)
                "overhead_s": round(wall - busy / workers, 2),
            }
        scaling: dict[str, float] = {}
        detector = Detector(spec)
        from graspbag.run.pipeline import run

        for n in copies:
            long = root / f"copies{n}.mcap"
            _concatenate(one, long, n)
            t0 = time.perf_counter()
            run(
                replace(template, input=long, output=root / f"copies{n}.out.mcap", force=True),
                detector=detector,
            )
            scaling[str(n)] = round(time.perf_counter() - t0, 3)
        per_copy = {k: round(v / int(k), 3) for k, v in scaling.items()}
        return {
            "bench": "fleet",
            "cpu": cpu_model(),
            "machine": machine(),
            "recordings": recordings,
            "frames_per_recording": frames,
            "model_load_s": round(load_s, 2),
            "executors": executors,
            "copies_wall_s": scaling,
            "copies_s_per_copy": per_copy,
            "linearity": round(per_copy[str(copies[-1])] / per_copy[str(copies[0])], 3),
        }
    finally:
        shutil.rmtree(root, ignore_errors=True)


def _concatenate(src: Path, dst: Path, n: int) -> None:
    """``n`` copies of a recording one after the other in time (log times and stamps shifted)."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    from graspbag.io.mcapwriter import McapOutput
    from graspbag.io.recordings import open_recording

    with open_recording(src) as rec:
        messages = list(rec.messages())
    span = messages[-1].log_time_ns - messages[0].log_time_ns + 33_000_000
    with McapOutput(dst, force=True) as out:
        ch = out.protobuf_channel("/camera/image/compressed", CompressedImage)
        for k in range(n):
            for m in messages:
                img = CompressedImage.FromString(m.data)
                t = m.log_time_ns + k * span
                img.timestamp.seconds, img.timestamp.nanos = divmod(t, 10**9)
                out.write_proto(ch, t, img)
