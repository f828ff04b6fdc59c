"""Cross-validation splits of the paper: image-wise and object-wise 5-fold, shape-wise 2-fold.

Every split is a list of folds; each fold names the image ids it tests on (everything else trains).
Nested cross-validation holds half of the objects out and cuts the other half into inner folds.
Folds of a split cover every image exactly once (image- and object-wise) or, shape-wise, are the
paper's two test sets: the first ≈20% of objects walking the shape classes in order, then the same
walking the reversed order. The shape-wise cut is always moved to a class boundary (the one nearest
to 20%), so no shape class is on both sides.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from graspbag.errors import DatasetError


class SplitKind(StrEnum):
    IMAGE = "image"
    OBJECT = "object"
    SHAPE = "shape"


@dataclass(frozen=True, slots=True)
class ImageKey:
    """What a split needs to know about an image."""

    image_id: int
    object_id: int | None
    shape_class: str | None


@dataclass(frozen=True, slots=True)
class Fold:
    index: int
    test_ids: frozenset[int]

    def is_test(self, image_id: int) -> bool:
        return image_id in self.test_ids


FOLDS = {SplitKind.IMAGE: 5, SplitKind.OBJECT: 5, SplitKind.SHAPE: 2}
HALVES = 2  #: nested cross-validation's outer split: the objects in two halves
INNER_FOLDS = 3  #: its inner object-wise folds, within the half that is not held out


def make_split(
    kind: SplitKind | str,
    images: Sequence[ImageKey],
    shape_order: Sequence[str] = (),
    seed: int = 0,
    test_fraction: float = 0.2,
    object_folds: int = FOLDS[SplitKind.OBJECT],
) -> list[Fold]:
    """Build the folds of one split kind over ``images`` (``object_folds`` of them object-wise)."""
    kind = SplitKind(kind)
    ids = [im.image_id for im in images]
    if len(set(ids)) != len(ids):
        raise DatasetError("image ids must be unique to build a split")
    rng = np.random.default_rng(seed)
    if kind is SplitKind.IMAGE:
        order = [ids[i] for i in rng.permutation(len(ids))]
        return [Fold(k, frozenset(order[k::5])) for k in range(5)]

    missing = [im.image_id for im in images if im.object_id is None]
    if missing:
        raise DatasetError(
            f"{kind.value}-wise split needs an object id for every image; {len(missing)} have none "
            f"(first: {missing[0]}); add them to z.txt or use --split image"
        )
    objects: dict[int, list[int]] = {}
    shape_of: dict[int, str | None] = {}
    for im in images:
        assert im.object_id is not None
        objects.setdefault(im.object_id, []).append(im.image_id)
        shape_of[im.object_id] = im.shape_class

    if kind is SplitKind.OBJECT:
        obj_ids = sorted(objects)
        if len(obj_ids) < object_folds:
            raise DatasetError(
                f"{object_folds} object-wise folds need as many objects; there are {len(obj_ids)}"
            )
        shuffled = [obj_ids[i] for i in rng.permutation(len(obj_ids))]
        return [
            Fold(k, frozenset(i for o in shuffled[k::object_folds] for i in objects[o]))
            for k in range(object_folds)
        ]

    unknown = sorted({str(s) for s in shape_of.values() if s is None or s not in shape_order})
    if unknown:
        raise DatasetError(
            f"shape-wise split: shape classes {unknown} are not in the class order {list(shape_order)}; "
            "add the object names to the shape table"
        )
    rank = {s: i for i, s in enumerate(shape_order)}
    walk = sorted(objects, key=lambda o: (rank[str(shape_of[o])], o))
    folds = []
    for k, seq in enumerate((walk, walk[::-1])):
        test = _whole_classes(seq, shape_of, test_fraction)
        folds.append(Fold(k, frozenset(i for o in test for i in objects[o])))
    return folds


def _whole_classes(walk: list[int], shape_of: dict[int, str | None], fraction: float) -> list[int]:
    """The prefix of ``walk`` ending at the class boundary nearest to ``fraction`` of the objects."""
    target = fraction * len(walk)
    boundaries = [i for i in range(1, len(walk)) if shape_of[walk[i]] != shape_of[walk[i - 1]]]
    if not boundaries:
        raise DatasetError("shape-wise split needs at least two shape classes")
    cut = min(boundaries, key=lambda b: (abs(b - target), b))
    return walk[:cut]


def nested_split(
    images: Sequence[ImageKey], holdout: int, seed: int = 0
) -> tuple[frozenset[int], list[Fold]]:
    """Nested object-wise cross-validation: the objects in ``HALVES`` halves; half ``holdout`` is held
    out of everything but the one measurement of the recipe chosen without it, and the rest is cut
    into ``INNER_FOLDS`` object-wise folds, on which recipes and their settings are compared.

    Returns (the held-out image ids, the inner folds over the rest)."""
    if not 0 <= holdout < HALVES:
        raise DatasetError(f"the held-out half must be in 0..{HALVES - 1}, got {holdout}")
    held = make_split(SplitKind.OBJECT, images, seed=seed, object_folds=HALVES)[holdout].test_ids
    rest = [im for im in images if im.image_id not in held]
    return held, make_split(SplitKind.OBJECT, rest, seed=seed, object_folds=INNER_FOLDS)
