"""The package's layers import only downwards: core ← io ← datasets ← model ← run ← fleet; review may use
core, io, datasets and model; bench and the CLI anything; ``graspbag.errors`` and ``graspbag.schemas``
everyone. Every import counts, the lazy ones inside functions too, and no two modules import each other
(directly or round a longer loop)."""

from __future__ import annotations

import ast
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ORDER = ("core", "io", "datasets", "model", "run", "fleet")
BASE = {"errors", "schemas", "__version__"}  #: importable from every layer
ANY = {"bench", "cli"}  #: may import every layer


def allowed(src: str, dst: str) -> bool:
    if dst in BASE or src == dst or src in ANY:
        return True
    if src == "review":
        return dst in ("core", "io", "datasets", "model")
    if src in ORDER and dst in ORDER:
        return ORDER.index(dst) < ORDER.index(src)
    return False


def _module(path: Path, package: Path, prefix: str) -> str:
    parts = path.relative_to(package).with_suffix("").parts
    name = ".".join((prefix, *parts))
    return name.removesuffix(".__init__")


def imports(package: Path, prefix: str = "graspbag") -> dict[str, set[str]]:
    """Every module of ``package`` (named under ``prefix``) → the graspbag modules it imports."""
    out: dict[str, set[str]] = {}
    for path in sorted(package.rglob("*.py")):
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                if node.module == prefix:
                    deps |= {f"{prefix}.{a.name}" for a in node.names}
                elif node.module.startswith(prefix + "."):
                    deps.add(node.module)
                    deps |= {f"{node.module}.{a.name}" for a in node.names}
            elif isinstance(node, ast.Import):
                deps |= {a.name for a in node.names if a.name.startswith(prefix + ".")}
        out[_module(path, package, prefix)] = deps
    return out


def layer(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "base"


def violations(package: Path, prefix: str = "graspbag") -> list[str]:
    """Imports against the direction, and import cycles between modules."""
    graph = imports(package, prefix)
    found = [
        f"{src} ({layer(src)}) imports {dst} ({layer(dst)})"
        for src, deps in graph.items()
        for dst in sorted(deps)
        if layer(src) != "base" and not allowed(layer(src), layer(dst))
    ]
    edges = {m: {d for d in deps if d in graph and d != m} for m, deps in graph.items()}
    found += [f"import cycle: {' -> '.join(c)}" for c in _cycles(edges)]
    return found


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_the_layers_import_downwards_only() -> None:
    assert violations(ROOT / "graspbag") == []


def test_the_layers_are_the_folders() -> None:
    folders = {p.name for p in (ROOT / "graspbag").iterdir() if p.is_dir() and not p.name.startswith("__")}
    assert folders == {*ORDER, "review", "bench"}
    modules = {p.stem for p in (ROOT / "graspbag").glob("*.py")}
    assert modules == {"__init__", "errors"}


def test_a_planted_violation_and_a_planted_cycle_are_found(tmp_path: Path) -> None:
    copy = tmp_path / "graspbag"
    shutil.copytree(ROOT / "graspbag", copy, ignore=shutil.ignore_patterns("__pycache__", "*.pt"))
    grasp = copy / "core" / "grasp.py"
    grasp.write_text(grasp.read_text() + "\n\ndef _planted():\n    from graspbag.run.pipeline import run\n")
    metric = copy / "core" / "metric.py"
    metric.write_text(metric.read_text() + "\n\ndef _loop():\n    from graspbag.core import transforms\n")
    transforms = copy / "core" / "transforms.py"
    transforms.write_text(transforms.read_text() + "\n\ndef _back():\n    import graspbag.core.metric\n")
    found = violations(copy)
    assert "graspbag.core.grasp (core) imports graspbag.run.pipeline (run)" in found
    assert any(v.startswith("import cycle:") and "graspbag.core.metric" in v for v in found), found


# --- one reader of untrusted bytes ---------------------------------------------------------------------

#: the container readers: the only modules that hand an input's bytes to the mcap or rosbags readers
READERS = {"graspbag.io.mcapscan", "graspbag.io.mcapreader", "graspbag.io.bagreader", "graspbag.io.ros1walk"}
#: the third-party modules that read a container (mcap's records and decoders only parse bytes given)
READING = ("mcap.reader", "mcap.stream_reader", "rosbags.rosbag1", "rosbags.rosbag2", "rosbags.highlevel")


def readers_outside(package: Path, prefix: str) -> list[str]:
    """``module imports LIBRARY`` for every import of a container-reading library outside READERS."""
    found = []
    for path in sorted(package.rglob("*.py")):
        module = _module(path, package, prefix)
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = (
                [node.module or ""] + [f"{node.module}.{a.name}" for a in node.names]
                if isinstance(node, ast.ImportFrom) and node.level == 0
                else [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else []
            )
            for name in names:
                if module not in READERS and any(name == r or name.startswith(r + ".") for r in READING):
                    found.append(f"{module} imports {name}")
    return sorted(set(found))


def test_only_the_container_readers_read_an_input() -> None:
    """Metadata, attachments, labels, an output read back: all through graspbag.io.recordings, whose
    readers bound inflation, account for damage and see the cancel token."""
    assert readers_outside(ROOT / "graspbag", "graspbag") == []
    assert readers_outside(ROOT / "cli", "graspbag.cli") == []


@pytest.mark.parametrize(
    "planted",
    [
        "from mcap.reader import make_reader",
        "import mcap.stream_reader",
        "from mcap import reader",
        "from rosbags.highlevel import AnyReader",
        "from rosbags.rosbag2 import Reader",
    ],
)
def test_a_planted_reader_import_is_found(tmp_path: Path, planted: str) -> None:
    copy = tmp_path / "graspbag"
    shutil.copytree(ROOT / "graspbag", copy, ignore=shutil.ignore_patterns("__pycache__", "*.pt"))
    target = copy / "review" / "preview.py"
    target.write_text(target.read_text() + f"\n\ndef _planted():\n    {planted}\n")
    found = readers_outside(copy, "graspbag")
    assert found and all(f.startswith("graspbag.review.preview imports ") for f in found), found
