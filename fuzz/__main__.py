"""``python -m fuzz TARGET|all [--time S] [--runs N] [--seed S] [--jobs N] [--ci]``: coverage-guided fuzzing of graspbag's parsers.

Each target runs in its own process (atheris + libFuzzer) for ``--time`` seconds from a corpus seeded
with the shipped fixtures and generated cases (``fuzz/corpus/TARGET``, kept between runs), with a
dictionary of the format's magic and markers, a per-input time limit and an address-space limit.
A crash, hang or out-of-memory input is saved under ``fuzz/findings/TARGET/``; minimise it
(``--minimise FILE``) and add it to ``tests/data/fuzz/TARGET/``, where the suite replays it.
Prints a table (executions, executions/s, coverage, corpus, crashes, hangs, out-of-memory);
exit 1 when anything was found.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
PER_INPUT_S = 20  #: an input that takes longer is a hang
MAX_LEN = {"ros2": 262144, "checkpoint": 524288}  #: bytes per input (others: 64 KiB)
RSS_LIMIT_MB = 3072  #: libFuzzer's own memory limit per process
#: ``--ci``: executions per target (about 15 s each on a 2-core AVX2 machine; checkpoint about 40 s, its
#: inputs are slow: 15 000 ran into the 60 s cap at 90 a second) from the seeds alone with a fixed seed,
#: so that the step's outcome is the commit's, not the machine's speed or the luck of the draw; ``--time``
#: stays a cap.
CI_RUNS = {
    "mcap": 8000, "ros1": 3000, "ros2": 5000, "images": 300000, "cornell": 300000, "entry": 3000, "checkpoint": 3000,
}  # fmt: skip
CI_SEED = 1
ADDRESS_SPACE = 16 << 30  #: the process's address-space limit (torch maps a lot of virtual memory)


def _seed(target: str, corpus: Path) -> None:
    from fuzz.targets import seeds

    corpus.mkdir(parents=True, exist_ok=True)
    for i, data in enumerate(seeds(target)):
        (corpus / f"seed-{i}").write_bytes(data)


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _limit() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (ADDRESS_SPACE, ADDRESS_SPACE))


def _worker(args: list[str], **kwargs: Any) -> subprocess.CompletedProcess[Any]:
    """A fuzzing process, its temporary files in a directory of its own, removed when it ends: libFuzzer
    ends a process without Python's exit handlers, so what the process's libraries would remove at exit
    (mcap_ros1's generated message modules, one directory per ROS 1 schema decoded; the targets' scratch)
    would otherwise stay in the system's temporary directory, a few hundred per run."""
    with tempfile.TemporaryDirectory(prefix="graspbag-fuzz-worker-") as scratch:
        env = {**os.environ, "PYTHONPATH": str(ROOT), "TMPDIR": scratch}
        env["PYTHONHASHSEED"] = "0"  # the same paths through the code for a libFuzzer seed
        return subprocess.run(args, cwd=ROOT, env=env, capture_output=True, check=False, **kwargs)


def run(
    target: str, seconds: int, jobs: int, runs: int = 0, seed: int = 0, corpus: Path | None = None
) -> dict[str, object]:
    """One target for ``seconds`` (or ``runs`` executions, whichever ends first; libFuzzer's ``seed``,
    0 for a random one) from ``corpus`` (``fuzz/corpus/TARGET`` when not given)."""
    corpus, findings = corpus or HERE / "corpus" / target, HERE / "findings" / target
    if not corpus.is_dir() or not any(corpus.iterdir()):
        _seed(target, corpus)
    findings.mkdir(parents=True, exist_ok=True)
    dictionary = HERE / "dicts" / f"{target}.dict"
    args = [
        sys.executable, "-m", "fuzz.worker", target, str(corpus),
        f"-max_total_time={seconds}", f"-timeout={PER_INPUT_S}", f"-rss_limit_mb={RSS_LIMIT_MB}",
        f"-artifact_prefix={findings}/", "-print_final_stats=1", f"-max_len={MAX_LEN.get(target, 65536)}",
    ]  # fmt: skip
    if dictionary.exists():
        args.append(f"-dict={dictionary}")
    if runs:
        args.append(f"-runs={runs}")
    if seed:
        args.append(f"-seed={seed}")
    if jobs > 1:
        args += [f"-jobs={jobs}", f"-workers={jobs}"]
    before = {p.name for p in findings.iterdir()}
    t0, cpu0 = time.monotonic(), _children_cpu()
    done = _worker(args, text=True, errors="replace", preexec_fn=_limit)
    wall, cpu = time.monotonic() - t0, _children_cpu() - cpu0
    log = done.stdout + done.stderr
    new = sorted(p for p in findings.iterdir() if p.name not in before)
    stats = {k: int(v) for k, v in re.findall(r"stat::(\w+):\s+(\d+)", log)}
    cov = re.findall(r"cov: (\d+)", log)
    return {
        "target": target,
        "seconds": round(wall, 1),
        "cpu_seconds": round(cpu, 1),  #: the fuzzing process's user + system time (the CPU-hour criterion)
        "executions": stats.get("number_of_executed_units", 0),
        "exec_per_s": stats.get("average_exec_per_sec", 0),
        "coverage": int(cov[-1]) if cov else 0,
        "corpus": sum(1 for _ in corpus.iterdir()),
        "crashes": sum(p.name.startswith("crash-") for p in new),
        "hangs": sum(p.name.startswith("timeout-") for p in new),
        "oom": sum(p.name.startswith("oom-") for p in new),
        "found": [str(p.relative_to(ROOT)) for p in new],
        "exit": done.returncode,  #: 0 when the time ran out with nothing found
        "log_tail": log[-3000:] if new or done.returncode else "",
    }


def line_coverage(target: str, corpus: Path | None = None) -> dict[str, float]:
    """The line coverage (percent) of the target's modules when its corpus is replayed, by coverage.py:
    what the fuzzer's inputs reach of the code they are aimed at (libFuzzer's own count is of edges,
    in every instrumented module)."""
    import importlib.util

    import coverage

    from fuzz.targets import TARGETS, replay

    files = {m: str(importlib.util.find_spec(m).origin) for m in TARGETS[target].modules}  # type: ignore[union-attr]
    cov = coverage.Coverage(include=list(files.values()), data_file=None)
    cov.start()
    for path in sorted((corpus or HERE / "corpus" / target).iterdir()):
        try:
            replay(target, path.read_bytes())
        except Exception:
            continue
    cov.stop()
    out = {}
    for module, file in files.items():
        _, statements, _, missing, _ = cov.analysis2(file)
        out[module] = round(100 * (1 - len(missing) / max(len(statements), 1)), 1)
    return out


def main() -> int:
    from fuzz.targets import TARGETS

    parser = argparse.ArgumentParser(prog="python -m fuzz", description=__doc__.splitlines()[0])
    parser.add_argument("target", choices=[*TARGETS, "all"])
    parser.add_argument("--time", type=int, default=60, help="seconds per target")
    parser.add_argument("--jobs", type=int, default=1, help="fuzzing processes per target")
    parser.add_argument("--runs", type=int, default=0, help="executions per target (0: until --time)")
    parser.add_argument("--seed", type=int, default=0, help="libFuzzer's random seed (0: a random one)")
    parser.add_argument(
        "--ci", action="store_true",
        help="the CI step: fixed executions per target and seed, from the seeds in a fresh corpus",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="one JSON line per target too")
    parser.add_argument(
        "--coverage", action="store_true",
        help="no fuzzing: the line coverage of each target's modules when its kept corpus is replayed",
    )  # fmt: skip
    parser.add_argument("--minimise", type=Path, metavar="FILE", help="shrink a found input (for --time s)")
    a = parser.parse_args()
    if a.minimise:
        out = a.minimise.with_name(a.minimise.name + ".min")
        _worker(
            [sys.executable, "-m", "fuzz.worker", a.target, "-minimize_crash=1", f"-max_total_time={a.time}",
             f"-exact_artifact_path={out}", f"-timeout={PER_INPUT_S}", str(a.minimise)],
        )  # fmt: skip
        print(f"{out} ({out.stat().st_size if out.exists() else 0} bytes)")
        return 0
    names = list(TARGETS) if a.target == "all" else [a.target]
    if a.coverage:
        for name in names:
            for module, percent in line_coverage(name).items():
                print(f"{name:<11} {module:<28} {percent:>5.1f} % of lines")
        return 0
    print(f"{'target':<11} {'seconds':>8} {'cpu s':>7} {'executions':>11} {'exec/s':>7} {'coverage':>9} "
          f"{'corpus':>7} {'crashes':>8} {'hangs':>6} {'oom':>4}")  # fmt: skip
    found = False
    for name in names:
        if a.ci:
            with tempfile.TemporaryDirectory(prefix=f"graspbag-fuzz-{name}-") as fresh:
                r = run(name, a.time, 1, CI_RUNS[name], CI_SEED, Path(fresh))
        else:
            r = run(name, a.time, a.jobs, a.runs, a.seed)
        print(f"{name:<11} {r['seconds']:>8} {r['cpu_seconds']:>7} {r['executions']:>11} {r['exec_per_s']:>7} "
              f"{r['coverage']:>9} {r['corpus']:>7} {r['crashes']:>8} {r['hangs']:>6} {r['oom']:>4}", flush=True)  # fmt: skip
        if a.json:
            import json

            print(json.dumps({k: v for k, v in r.items() if k != "log_tail"}), flush=True)
        for path in r["found"]:  # type: ignore[attr-defined]
            print(f"  found {path}")
        if r["log_tail"]:
            print(r["log_tail"])
        found = found or bool(r["found"]) or r["exit"] != 0  # a fuzzer that did not run is a failure too
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
