"""A worker task that kills its worker process (for the fleet's tests; patched in by them).

``GRASPBAG_TEST_KILL_WORKER_ON=rel[:other]`` kills the worker that takes recording ``rel`` (once the
output of recording ``other`` is being written, when named). Spawned workers import this module by
name, so it lives at the top of ``tests``.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from graspbag.fleet import worker
from graspbag.fleet.manifest import OUTPUT_SUFFIX, Item


def killing_task(item: Item, template: Any) -> dict[str, Any]:
    rel, _, other = os.environ.get("GRASPBAG_TEST_KILL_WORKER_ON", "").partition(":")
    if rel == item.rel and worker._in_worker():
        name, deadline = f"{Path(other).name}{OUTPUT_SUFFIX}", time.monotonic() + 60
        while other and time.monotonic() < deadline and not (item.output.parent / name).exists():
            if any(item.output.parent.glob(f".{name}.*.part")):
                break
            time.sleep(0.01)
        os._exit(9)
    return worker.process_one(item, template, worker.DETECTOR, worker.WORKER_CANCEL)
