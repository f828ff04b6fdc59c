"""Checkpoints shipped in the package, chosen by name (``--model NAME``, or a checkpoint's path).

- ``demo``: SYNTHETIC-DATA DEMO WEIGHTS, NOT FOR REAL ROBOTS — trained by ``graspbag train`` on
  graspbag's own synthetic Cornell-format data (``docs/demo-model.md``). The default: it matches the
  shipped synthetic fixture recordings.
- ``cornell-sample``: trained on the 50 real Cornell images of the sample, for real tabletop images
  (``docs/real-model.md``); not for driving a robot. One pass a frame.
- ``cornell-sample-x4``: the same recipe with its training copies turned over the whole circle and
  mirrored, run with four test-time views a frame (``--tta 4``, every one a pose it trained on): right
  more often on unseen objects for four times the network's work.

None has been trained on enough data to drive a robot.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from graspbag.errors import CheckpointError

DEMO_LABEL = "synthetic-data demo weights, not for real robots"
CORNELL_SAMPLE_LABEL = (
    "trained on 50 real Cornell images; tabletop objects on a plain background; not for driving a robot"
)
CORNELL_SAMPLE_X4_LABEL = (
    "trained on 50 real Cornell images in every pose, run with 4 views a frame; tabletop objects on a "
    "plain background; not for driving a robot"
)


@dataclass(frozen=True, slots=True)
class Shipped:
    name: str
    file: str
    label: str
    use: str  #: when to pick it


SHIPPED = {
    m.name: m
    for m in (
        Shipped("demo", "demo.pt", DEMO_LABEL, "the shipped synthetic fixtures; a first look at the tool"),
        Shipped("cornell-sample", "cornell-sample.pt", CORNELL_SAMPLE_LABEL, "real tabletop camera images"),
        Shipped(
            "cornell-sample-x4",
            "cornell-sample-x4.pt",
            CORNELL_SAMPLE_X4_LABEL,
            "real tabletop camera images, where four network passes a frame fit the time (right more often)",
        ),
    )
}
DEFAULT_MODEL = "demo"


def shipped_path(name: str) -> Path:
    """Where a shipped checkpoint is (it may be absent from a partial install)."""
    return Path(str(resources.files("graspbag.model.shipped").joinpath(SHIPPED[name].file)))


def demo_checkpoint() -> Path:
    """Path of the shipped demo checkpoint."""
    return shipped_path("demo")


def resolve_model(ref: str | Path) -> Path:
    """A shipped model's name, or a checkpoint path."""
    if str(ref) in SHIPPED:
        path = shipped_path(str(ref))
        if not path.is_file():
            raise CheckpointError(f"the shipped model {ref!r} is not in this install ({path})")
        return path
    path = Path(ref)
    if not path.is_file():
        names = ", ".join(SHIPPED)
        raise CheckpointError(f"{path}: no such checkpoint file (shipped models, by name: {names})")
    return path


def label_of(path: Path, provenance: dict[str, object]) -> str:
    """The label a checkpoint carries (the shipped ones always say what they are)."""
    for m in SHIPPED.values():
        if path.resolve() == shipped_path(m.name).resolve():
            return m.label
    return str(provenance.get("label") or provenance.get("data") or "")
