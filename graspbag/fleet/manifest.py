"""A fleet's recordings and its record of them: discovery by content, the output path of each, the
content fingerprint, the resumable manifest (``OUT/fleet.json``), the fleet's configuration and summary."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from graspbag.errors import ConfigError, ExitCode, OutputError
from graspbag.io.files import write_atomic
from graspbag.io.recordings import MCAP_MAGIC, ROS1_MAGIC, CancelToken, check
from graspbag.run.status import Status

FLEET_FORMAT = "graspbag-fleet 1"


MANIFEST = "fleet.json"


OUTPUT_SUFFIX = ".graspbag.mcap"


@dataclass(frozen=True, slots=True)
class Item:
    input: Path
    rel: str  #: the recording's path relative to the input it was found under
    output: Path


def _is_recording(path: Path) -> bool:
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    if not path.is_file() or path.name.endswith(OUTPUT_SUFFIX):
        return False
    try:
        with path.open("rb") as f:
            head = f.read(16)
    except OSError:
        return False
    return head.startswith(MCAP_MAGIC) or head.startswith(ROS1_MAGIC)


def discover(
    inputs: Sequence[Path], list_file: Path | None = None, cancel: CancelToken | None = None
) -> list[tuple[Path, str]]:
    """(recording, relative path) for every recording in ``inputs`` and ``list_file`` (one path per
    line, ``#`` comments): files by content, ROS 2 bag directories as one recording (their files are not
    listed again), other directories searched recursively. graspbag outputs are left out. A cancel
    raises :class:`~graspbag.errors.Interrupted` at the next directory."""
    paths = list(inputs)
    if list_file is not None:
        try:
            lines = list_file.read_text(encoding="utf-8").splitlines()
        except OSError as err:
            raise ConfigError(f"--from {list_file}: cannot read it: {err.strerror or err}") from err
        base = list_file.parent
        for line in lines:
            line = line.split("#", 1)[0].strip()
            if line:
                p = Path(line)
                paths.append(p if p.is_absolute() else base / p)
    found: dict[Path, str] = {}
    for p in paths:
        if not p.exists():
            raise ConfigError(f"{p}: no such file or directory")
        if _is_recording(p) or p.is_file():
            found.setdefault(p.resolve(), p.name)
            continue
        for root, dirs, files in os.walk(p, followlinks=False):
            r = Path(root)
            check(cancel, r)
            keep = []
            for d in sorted(dirs):
                if _is_recording(r / d):
                    found.setdefault((r / d).resolve(), str((r / d).relative_to(p)))
                else:
                    keep.append(d)
            dirs[:] = keep
            for name in sorted(files):
                f = r / name
                if _is_recording(f):
                    found.setdefault(f.resolve(), str(f.relative_to(p)))
    return sorted(((path, rel) for path, rel in found.items()), key=lambda x: x[1])


def plan(found: Sequence[tuple[Path, str]], out_dir: Path) -> list[Item]:
    """One output per recording: ``rel`` without ``.mcap``/``.bag`` plus ``.graspbag.mcap``, the suffix
    kept where dropping it would make two outputs collide."""

    def stem(rel: str) -> str:
        return rel.removesuffix(".mcap").removesuffix(".bag")

    counts: dict[str, int] = {}
    for _p, rel in found:
        counts[stem(rel)] = counts.get(stem(rel), 0) + 1
    items: list[Item] = []
    rels: set[str] = set()
    for path, rel in found:
        name = stem(rel) if counts[stem(rel)] == 1 else rel
        while name in rels:  # the same relative path under two inputs
            name = f"{name}~{len(rels)}"
        rels.add(name)
        items.append(Item(path, name, out_dir / f"{name}{OUTPUT_SUFFIX}"))
    return items


def fingerprint(path: Path) -> dict[str, Any]:
    """Size, mtime and a content hash (first and last MiB of every file, with the sizes): cheap on a
    week of logs, and it changes when a recording is rewritten or appended to."""
    from graspbag.io.recordings import files_read

    h = hashlib.blake2b(digest_size=16)
    size, mtime = 0, 0.0
    for f in files_read(path) if path.is_dir() else [path]:
        st = f.stat()
        size += st.st_size
        mtime = max(mtime, st.st_mtime)
        h.update(f.name.encode() + st.st_size.to_bytes(8, "little"))
        with f.open("rb") as fh:
            h.update(fh.read(1 << 20))
            if st.st_size > 2 << 20:
                fh.seek(-(1 << 20), os.SEEK_END)
                h.update(fh.read(1 << 20))
    return {"size": size, "mtime": round(mtime, 3), "fingerprint": h.hexdigest()}


@dataclass(slots=True)
class Manifest:
    path: Path
    entries: dict[str, dict[str, Any]] = field(default_factory=dict)

    @staticmethod
    def load(out_dir: Path) -> Manifest:
        path = out_dir / MANIFEST
        if not path.exists():
            return Manifest(path)
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as err:
            raise OutputError(
                f"{path}: an unreadable fleet manifest ({err}); move it away to start afresh"
            ) from err
        if doc.get("format") != FLEET_FORMAT:
            raise OutputError(f"{path}: not a graspbag fleet manifest (format {doc.get('format')!r})")
        return Manifest(path, {e["recording"]: e for e in doc["recordings"]})

    def write(self) -> None:
        """Atomically: a temporary file beside it, then a rename; when that fails the last good manifest
        stays in place (:class:`~graspbag.io.files.WriteFailed`)."""
        doc = {"format": FLEET_FORMAT, "recordings": [self.entries[k] for k in sorted(self.entries)]}
        write_atomic(self.path, json.dumps(doc, indent=1, sort_keys=True) + "\n", "fleet manifest")


@dataclass(frozen=True, slots=True)
class FleetConfig:
    out_dir: Path
    executor: str = "local"  #: local, processes, ray
    workers: int = 1
    ray_address: str | None = None  #: None: a local Ray; "auto": RAY_ADDRESS
    resume: bool = False
    gpus_per_worker: float = 0.0

    def __post_init__(self) -> None:
        if self.executor not in ("local", "processes", "ray"):
            raise ConfigError(f"unknown executor {self.executor!r}")
        if self.workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {self.workers}")


@dataclass(slots=True)
class FleetSummary:
    entries: list[dict[str, Any]]
    wall_s: float
    manifest: Path
    #: why the fleet stopped taking recordings, or could not write its manifest or report (exit 1)
    write_failures: list[str] = field(default_factory=list)

    def count(self, status: str) -> int:
        return sum(e["status"] == status for e in self.entries)

    @property
    def exit_code(self) -> int:
        if self.write_failures:
            return ExitCode.ERROR
        if self.count(Status.INTERRUPTED):
            return ExitCode.INTERRUPTED
        ran = [e for e in self.entries if e["status"] != Status.SKIPPED]
        if ran and all(e["status"] == Status.FAILED for e in ran):
            return ExitCode.ERROR
        failed = self.count(Status.FAILED) or self.count(Status.DAMAGED)
        return ExitCode.DAMAGED if failed else ExitCode.OK


Progress = Callable[[dict[str, Any], int, int], None]  #: (entry just finished, done, total)


def fingerprint_fields(entry: dict[str, Any]) -> dict[str, Any]:
    return {k: entry[k] for k in ("size", "mtime", "fingerprint") if k in entry}
