"""Foxglove layouts for graspbag's outputs, in the viewer's layout import format.

The import format (Foxglove's "Import from file" and Lichtblick's) is one JSON object: ``configById``
(panel id ``Type!name`` → that panel's config), ``layout`` (a mosaic tree: a panel id, or
``{"first", "second", "direction", "splitPercentage"}``), ``globalVariables``, ``userNodes`` and
``playbackConfig``. The panel configs are the same objects Foxglove's Python SDK (``foxglove.layouts``)
writes; the SDK itself serialises to a newer container format (``{"version": 1, "content": ...}``) rather
than this one, so graspbag writes the import format directly.

For each camera topic of a ``graspbag run`` output, per viewer (:class:`Viewer`):

- ``foxglove`` (Foxglove's current app): an Image panel on the copied camera topic with its annotations
  enabled and the heatmap as an image overlay (``imageMode.overlayTopics``); the heatmap itself when the
  input was not copied;
- ``lichtblick`` (Lichtblick, which has no image overlays: its ``imageMode`` takes ``imageTopic``,
  ``calibrationTopic``, ``annotations`` and display settings only): the camera's Image panel and, beside
  it, an Image panel on the heatmap, the annotations enabled on both (they share the image's stamp and
  frame id, so they line up on either).

Below, a Plot of the per-stage latency and a Raw Messages panel on the first camera's hypotheses (the
same config keys in both viewers).
"""

from __future__ import annotations

import json
from enum import StrEnum
from pathlib import Path
from typing import Any

from graspbag.errors import OutputError, RecordingError
from graspbag.io.files import write_atomic
from graspbag.io.outputs import LATENCY_TOPIC, STAGES, run_metadata

#: the stage colours of the latency plot (Foxglove's own palette order)
_COLOURS = ("#4e98e2", "#f5774d", "#f7df71", "#5cd6a9", "#a395e2", "#61cbff")


class Viewer(StrEnum):
    """Which viewer a layout is for (their Image panels read different config keys)."""

    FOXGLOVE = "foxglove"
    LICHTBLICK = "lichtblick"


def _image_panel(image_topic: str, annotations: str, heatmap: str | None) -> dict[str, Any]:
    mode: dict[str, Any] = {
        "imageTopic": image_topic,
        "annotations": {annotations: {"visible": True}},
        "synchronize": False,
    }
    if heatmap is not None:
        mode["overlayTopics"] = [
            {"id": "heatmap", "topic": heatmap, "visible": True, "opacity": 0.5, "blendMode": "alpha"}
        ]
    return {"imageMode": mode}


def _split(ids: list[Any], direction: str) -> Any:
    """A balanced mosaic tree over ``ids``."""
    if len(ids) == 1:
        return ids[0]
    half = len(ids) // 2
    return {
        "first": _split(ids[:half], direction),
        "second": _split(ids[half:], direction),
        "direction": direction,
        "splitPercentage": 100 * half / len(ids),
    }


def layout_for(
    prefixes: dict[str, str], copies: dict[str, str], viewer: Viewer | str = Viewer.FOXGLOVE
) -> dict[str, Any]:
    """The layout of a run whose camera topic ``T`` has outputs under ``prefixes[T]`` and its copy
    (when the input was copied) at ``copies[T]``, for ``viewer``."""
    viewer = Viewer(viewer)
    if not prefixes:
        raise OutputError("no camera topics: graspbag run wrote no annotations to lay out")
    config: dict[str, Any] = {}
    images = []
    for k, (topic, prefix) in enumerate(sorted(prefixes.items())):
        panel = f"Image!graspbag{k}"
        copy = copies.get(topic)
        heatmap, annotations = f"{prefix}/heatmap", f"{prefix}/annotations"
        if viewer is Viewer.FOXGLOVE:
            config[panel] = _image_panel(copy or heatmap, annotations, heatmap if copy else None)
            images.append(panel)
            continue
        pair = []
        if copy:
            config[panel] = _image_panel(copy, annotations, None)
            pair.append(panel)
        config[f"{panel}-heatmap"] = _image_panel(heatmap, annotations, None)
        pair.append(f"{panel}-heatmap")
        images.append(_split(pair, "column"))  # the camera above its heatmap
    config["Plot!graspbag-latency"] = {
        "paths": [
            {
                "value": f"{LATENCY_TOPIC}.{stage}_ms",
                "enabled": True,
                "timestampMethod": "receiveTime",
                "color": _COLOURS[i % len(_COLOURS)],
                "label": stage,
            }
            for i, stage in enumerate(STAGES)
        ],
        "showLegend": True,
        "legendDisplay": "floating",
        "xAxisVal": "timestamp",
        "yAxisLabel": "ms per frame",
    }
    first = sorted(prefixes)[0]
    config["RawMessages!graspbag-hypotheses"] = {
        "topicPath": f"{prefixes[first]}/hypotheses",
        "diffEnabled": False,
        "expansion": "auto",
    }
    return {
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1},
        "layout": {
            "first": _split(images, "row"),
            "second": {
                "first": "Plot!graspbag-latency",
                "second": "RawMessages!graspbag-hypotheses",
                "direction": "row",
                "splitPercentage": 60,
            },
            "direction": "column",
            "splitPercentage": 65,
        },
    }


def layout_of_output(path: Path, viewer: Viewer | str = Viewer.FOXGLOVE) -> dict[str, Any]:
    """The layout for a ``graspbag run`` output, from its ``graspbag.run`` metadata."""
    meta = run_metadata(path).get("graspbag.run")
    if meta is None or "outputs" not in meta:
        raise RecordingError(
            f"{path}: no graspbag.run metadata with outputs; is it an output of graspbag run?"
        )
    return layout_for(json.loads(meta["outputs"]), json.loads(meta.get("copies", "{}")), viewer)


def write_layout(output: Path, layout_path: Path, viewer: Viewer | str = Viewer.FOXGLOVE) -> None:
    text = json.dumps(layout_of_output(output, viewer), indent=2, sort_keys=True) + "\n"
    write_atomic(layout_path, text, "layout")
