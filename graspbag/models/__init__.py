"""The shipped demo checkpoint: SYNTHETIC-DATA DEMO WEIGHTS, NOT FOR REAL ROBOTS.

It was trained by ``graspbag train`` on graspbag's own synthetic Cornell-format data (see
``docs/demo-model.md`` for the commands and its evaluation table). It shows the tool working end to
end; it has never seen a real camera image and must not drive a robot.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

DEMO_LABEL = "synthetic-data demo weights, not for real robots"


def demo_checkpoint() -> Path:
    """Path of the shipped demo checkpoint."""
    return Path(str(resources.files("graspbag.models").joinpath("demo.pt")))
