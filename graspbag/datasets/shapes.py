"""The shape-class table (object name → shape class), shipped as data with its rationale (SHAPES.md)."""

from __future__ import annotations

from functools import cache
from importlib import resources


@cache
def shape_table() -> dict[str, str]:
    """Object name → shape class, in the table's order."""
    text = resources.files("graspbag.datasets").joinpath("data/shape_classes.csv").read_text("utf-8")
    table: dict[str, str] = {}
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        name, shape = (field.strip() for field in line.split(","))
        table[name] = shape
    return table


@cache
def shape_order() -> tuple[str, ...]:
    """Shape classes in the order the shape-wise split walks through them."""
    return tuple(dict.fromkeys(shape_table().values()))


def shape_class(object_name: str | None) -> str | None:
    """The shape class of an object name, or ``None`` when the name is not in the table."""
    return None if object_name is None else shape_table().get(object_name)
