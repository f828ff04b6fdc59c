"""The closed sets of output options, one definition each (the CLI's choices come from here)."""

from __future__ import annotations

from enum import StrEnum
from typing import TypeVar

from graspbag.errors import ConfigError


class Compression(StrEnum):
    """MCAP chunk compression of an output."""

    LZ4 = "lz4"
    ZSTD = "zstd"
    NONE = "none"


class Heatmaps(StrEnum):
    """What the heatmap topic shows: the valid hypotheses' maps, the top one's, or no heatmap topic."""

    ALL = "all"
    TOP = "top"
    NONE = "none"


class Copy(StrEnum):
    """Which input topics an output carries besides graspbag's own: the images (and their labels),
    every topic (the whole recording plus the annotations), or none."""

    IMAGES = "images"
    ALL = "all"
    NONE = "none"


E = TypeVar("E", bound=StrEnum)


def choice(kind: type[E], value: str, flag: str) -> E:
    """``value`` as a member of ``kind``, else a :class:`ConfigError` naming ``flag`` and the choices."""
    try:
        return kind(value)
    except ValueError:
        raise ConfigError(f"{flag} {value!r}: use one of {', '.join(m.value for m in kind)}") from None


def values(kind: type[StrEnum]) -> list[str]:
    return [m.value for m in kind]
