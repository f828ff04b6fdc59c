"""The Cornell-like scenes of ``graspbag synth --scene cornell``: deterministic, labelled across the
object where it is, with Cornell's label statistics, and the textured scene's bytes unchanged."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from graspbag.core.grasp import Grasp, angle_difference
from graspbag.datasets.cornell import read_cornell
from graspbag.datasets.scenes import PARTS, _object_mask, label, table_scene
from graspbag.datasets.synth import CORNELL_CLASSES, TEXTURED_CLASSES, SynthConfig, generate
from graspbag.errors import ConfigError
from tests.helpers import tree_digest

SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "data" / "cornell-sample"


@pytest.fixture(scope="module")
def cornell_like(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("scenes") / "ds"
    generate(out, SynthConfig(objects_per_class=3, views=2, seed=7, scene="cornell"))
    return out


def test_a_cornell_scene_is_deterministic_and_reads_as_cornell(cornell_like: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    generate(again, SynthConfig(objects_per_class=3, views=2, seed=7, scene="cornell"))
    assert tree_digest(again) == tree_digest(cornell_like)
    ds = read_cornell(cornell_like)
    assert ds.report.images == len(CORNELL_CLASSES) * 6 and ds.report.objects == len(CORNELL_CLASSES) * 3
    assert {s.shape_class for s in ds.samples} == {f"synth_{c}" for c in CORNELL_CLASSES}
    assert all(len(s.positives) >= 1 for s in ds.samples)


def test_the_scene_picks_its_classes_and_refuses_others() -> None:
    assert SynthConfig().classes == TEXTURED_CLASSES
    assert SynthConfig(scene="cornell").classes == CORNELL_CLASSES
    assert SynthConfig(scene="cornell", classes=("tool", "bar")).classes == ("tool", "bar")
    with pytest.raises(ConfigError, match="unknown classes \\['tool'\\] for the textured scene"):
        SynthConfig(classes=("tool",))
    with pytest.raises(ConfigError, match="unknown scene 'studio'; supported: textured, cornell"):
        SynthConfig(scene="studio")


def _inside(mask: np.ndarray, origin: np.ndarray, p: np.ndarray) -> bool:
    x, y = np.round(p + origin).astype(int)
    return bool(0 <= y < mask.shape[0] and 0 <= x < mask.shape[1] and mask[y, x])


@pytest.mark.parametrize("cls", sorted(PARTS))
def test_every_label_closes_across_the_object(cls: str) -> None:
    """The centre of each positive is on the object and both plates are off it, the opening is the
    object's extent there plus the margins and never more than the gripper opens."""
    margin, opening = 7.0, 100.0
    for seed in range(6):
        rng = np.random.default_rng(seed)
        part = PARTS[cls](rng)
        mask, origin = _object_mask(part)
        grasps = label(part, rng, 20.0, margin, opening)
        assert grasps, f"{cls} seed {seed}: no positive"
        for g in grasps:
            assert g.w_px <= opening and g.w_px > 2 * margin
            near = [
                _inside(mask, origin, g.centre + np.array([dx, dy])) for dx in (-4, 0, 4) for dy in (-4, 0, 4)
            ]
            assert any(near), f"{cls} seed {seed}: centre {g.centre} off the object"
            for plate in g.plate_centres():
                assert not _inside(mask, origin, plate), f"{cls} seed {seed}: a plate on the object"


def test_a_part_too_wide_to_close_on_gets_no_label_there() -> None:
    part = PARTS["carton"](np.random.default_rng(0))
    widths = [g.w_px for g in label(part, np.random.default_rng(0), 20.0, 7.0, 1000.0)]
    narrow = label(part, np.random.default_rng(0), 20.0, 7.0, min(widths) + 1)
    assert 0 < len(narrow) < len(widths) and all(g.w_px <= min(widths) + 1 for g in narrow)


def test_the_table_is_as_light_as_cornells() -> None:
    """The standard crop's lower middle, where objects lie: the real sample's median is 229/219/218."""
    medians = [
        np.median(table_scene(np.random.default_rng(s))[350:410, 160:480].reshape(-1, 3), 0) for s in range(6)
    ]
    assert np.all(np.abs(np.median(medians, 0) - [229, 219, 218]) < 15)


def _positive_stats(root: Path) -> tuple[np.ndarray, np.ndarray]:
    ds = read_cornell(root)
    grasps = [Grasp.from_corners(c) for s in ds.samples for c in s.positives]
    return np.array([g.w_px for g in grasps]), np.array([len(s.positives) for s in ds.samples])


def test_the_labels_have_cornells_widths(cornell_like: Path) -> None:
    """Openings and positives per image as the real sample's (when it is beside the checkout; else the
    figures it gave: widths 24-54 px between the quartiles, 2-8 positives an image)."""
    widths, counts = _positive_stats(cornell_like)
    real_q = (24.3, 54.4)
    if SAMPLE.is_dir():
        real_widths, _ = _positive_stats(SAMPLE)
        real_q = tuple(np.percentile(real_widths, [25, 75]))
    q = np.percentile(widths, [25, 75])
    assert abs(q[0] - real_q[0]) < 10 and abs(q[1] - real_q[1]) < 12, (q, real_q)
    assert counts.min() >= 1 and counts.max() <= 8 and 2 <= np.median(counts) <= 5


def test_positives_are_drawn_with_an_annotators_jitter() -> None:
    """Two labellings of one object differ by a few degrees and pixels, never by more."""
    part = PARTS["slab"](np.random.default_rng(3))
    a = label(part, np.random.default_rng(1), 20.0, 7.0, 100.0)
    b = label(part, np.random.default_rng(2), 20.0, 7.0, 100.0)
    assert len(a) == len(b)
    for g, h in zip(a, b, strict=True):
        assert 0 < math.dist(g.centre, h.centre) < 10
        assert angle_difference(g.theta_rad, h.theta_rad) < math.radians(20)
