from __future__ import annotations

import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from graspbag.cli.main import cli

from graspbag.core.grasp import Grasp, angle_difference
from graspbag.datasets.cornell import GraspSample, read_cornell
from graspbag.datasets.cornell_mcap import (
    ANNOTATION_TOPIC,
    IMAGE_TOPIC,
    LABEL_TOPIC,
    load_dataset,
    read_cornell_mcap,
    write_cornell_mcap,
)
from graspbag.datasets.preprocess import AugmentConfig, PreprocessConfig, random_augmentation, warp_image
from graspbag.datasets.shapes import shape_order, shape_table
from graspbag.datasets.splits import ImageKey, SplitKind, make_split
from graspbag.datasets.synth import SHAPES, Shape, SynthConfig, generate
from graspbag.errors import DatasetError, OutputError
from tests.helpers import tree_digest


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "ds"
    generate(out, SynthConfig(objects_per_class=2, views=2, seed=3))
    return out


def same_samples(a: tuple[GraspSample, ...], b: tuple[GraspSample, ...]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.label() == y.label()
        assert np.array_equal(x.positives, y.positives) and np.array_equal(x.negatives, y.negatives)
        assert x.read_png() == y.read_png()


# --- the synthetic generator ------------------------------------------------------------------------


def test_synth_is_deterministic_and_reads_as_cornell(synth_dir: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    generate(again, SynthConfig(objects_per_class=2, views=2, seed=3))
    assert tree_digest(again) == tree_digest(synth_dir)
    ds = read_cornell(synth_dir)
    assert ds.report.images == 8 * 2 * 2 and ds.report.layout == "folders"
    assert ds.report.objects == 16 and ds.report.has_z
    assert {s.shape_class for s in ds.samples} == {f"synth_{c}" for c in SHAPES}
    first = ds.samples[0]
    assert first.read_image().shape == (480, 640, 3)
    assert (synth_dir / "01" / "pcd0100r.png").is_file()
    assert b"\r\n" in (synth_dir / "01" / "pcd0100cpos.txt").read_bytes()


def test_synth_refuses_to_overwrite(synth_dir: Path) -> None:
    with pytest.raises(OutputError, match="already exists; pass --force"):
        generate(synth_dir, SynthConfig(objects_per_class=1, views=1))


def test_image_ids_past_four_digits_read(tmp_path: Path) -> None:
    """A synthetic set of over 9 900 images names its last ones pcd10000...: they are read like the rest."""
    root = tmp_path / "big"
    root.mkdir()
    corners = "10 10\n40 10\n40 30\n10 30\n"
    for image_id, folder in ((9999, "99"), (10000, "100"), (123456, "1234")):
        (root / folder).mkdir()
        _ok, png = cv2.imencode(".png", np.zeros((48, 64, 3), np.uint8))
        (root / folder / f"pcd{image_id:04d}r.png").write_bytes(png.tobytes())
        (root / folder / f"pcd{image_id:04d}cpos.txt").write_text(corners)
    dataset = read_cornell(root)
    assert [s.image_id for s in dataset.samples] == [9999, 10000, 123456]
    assert dataset.report.other_files == {}


@pytest.mark.parametrize("cls", sorted(SHAPES))
def test_synthetic_grasps_follow_the_shape(cls: str) -> None:
    cfg = SynthConfig()
    for seed in range(3):
        shape = SHAPES[cls](np.random.default_rng(seed), cfg)

        def inside(p: np.ndarray, shape: Shape = shape) -> bool:
            inner = any(
                cv2.pointPolygonTest(poly.astype(np.float32), tuple(map(float, p)), False) >= 0
                for poly in shape.outer
            )
            hole = any(
                cv2.pointPolygonTest(poly.astype(np.float32), tuple(map(float, p)), False) > 0
                for poly in shape.holes
            )
            return inner and not hole

        assert shape.positives, cls
        for g in shape.positives:
            assert g.w_px <= cfg.max_opening_px + 1e-9
            # The jaws close on the object: its centre is on it, both plates just off it.
            assert inside(g.centre), (cls, g)
            for c in g.plate_centres():
                assert not inside(c), (cls, g)
            # The object is really between the plates along the closing axis.
            assert inside(g.centre + g.opening_direction * (g.w_px / 2 - cfg.margin_px - 1.5))


@pytest.mark.parametrize(
    ("cls", "modes"), [("ell", 2), ("tee", 2), ("cross", 2), ("box", 2), ("disk", 6), ("ring", 4)]
)
def test_synthetic_grasps_are_ambiguous(cls: str, modes: int) -> None:
    shape = SHAPES[cls](np.random.default_rng(0), SynthConfig())
    angles: list[float] = []
    for g in shape.positives:
        if all(angle_difference(g.theta_rad, a) > math.radians(20) for a in angles):
            angles.append(g.theta_rad)
    assert len(angles) >= modes


def test_bar_is_graspable_along_its_length() -> None:
    shape = SHAPES["bar"](np.random.default_rng(0), SynthConfig())
    xs = sorted(g.x_px for g in shape.positives)
    assert len(xs) >= 4 and xs[-1] - xs[0] > 80


# --- the Cornell reader -----------------------------------------------------------------------------


def test_reader_on_the_real_sample(cornell_sample: Path) -> None:
    ds = read_cornell(cornell_sample)
    r = ds.report
    assert (r.images, r.positives, r.negatives, r.objects, r.object_names) == (50, 233, 145, 14, 9)
    assert r.layout == "folders" and r.has_z and r.has_background_mapping
    assert not r.images_missing_from_z and not r.images_without_positives
    s = ds.samples[0]
    assert (s.image_id, s.object_id, s.object_name, s.shape_class, s.background) == (
        100,
        26,
        "Remote_Controller",
        "box",
        "pcdb_0013",
    )


def test_reader_reports_every_quirk(cornell_sample: Path, tmp_path: Path) -> None:
    flat = tmp_path / "flat"
    flat.mkdir()
    for name in (
        "pcd0100r.png",
        "pcd0100cpos.txt",
        "pcd0100cneg.txt",
        "pcd0101r.png",
        "pcd0101cpos.txt",
        "pcd0102r.png",
        "pcd0103r.png",
        "pcd0103cpos.txt",
    ):
        shutil.copy(cornell_sample / "01" / name, flat / name)
    (flat / "pcd0101cpos.txt").write_text("NaN NaN\n1 1\n2 2\n3 3\n" + (flat / "pcd0101cpos.txt").read_text())
    (flat / "pcd0103cpos.txt").write_text("")  # no positives
    (flat / "pcd0104cpos.txt").write_text("1 1\n2 1\n2 2\n1 2\n")  # no image
    (flat / "pcd0100d.tiff").write_bytes(b"depth")
    (flat / "z.txt").write_text(
        "0100 26 Remote_Controller pcdb_0013\n0100 26 Remote_Controller pcdb_0013\n"
        "0103 27 Stapler pcdb_0013\n"
    )
    r = read_cornell(flat).report
    assert r.layout == "flat" and r.images == 2
    assert r.nan_groups_skipped == 1 and r.files_with_nan == ["pcd0101cpos.txt"]
    assert r.images_missing_from_z == [101]
    assert r.images_without_rectangle_files == [102]
    assert r.images_without_positives == [103]
    assert r.rectangle_files_without_image == [104]
    assert r.other_files == {}  # the depth image is read as one (and would fail only where depth is used)
    assert r.depth_images == 1
    text = "\n".join(r.lines())
    assert "skipped 1 rectangles with NaN vertices in pcd0101cpos.txt" in text
    assert "images missing from z.txt (no object id): 1: pcd0101" in text


def test_reader_errors_name_the_place(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="not a directory"):
        read_cornell(tmp_path / "nope")
    with pytest.raises(DatasetError, match="no usable images"):
        read_cornell(tmp_path)


def test_shape_table_covers_every_cornell_name(cornell_sample: Path) -> None:
    names = {line.split()[2] for line in (cornell_sample / "z.txt").read_text().splitlines() if line.strip()}
    assert names <= set(shape_table())
    assert len(names) == 98


# --- splits ------------------------------------------------------------------------------------------


def keys_of(samples: tuple[GraspSample, ...]) -> list[ImageKey]:
    return [ImageKey(s.image_id, s.object_id, s.shape_class) for s in samples]


@pytest.mark.parametrize("kind", ["image", "object"])
def test_five_fold_splits_cover_every_image_once(synth_dir: Path, kind: str) -> None:
    keys = keys_of(read_cornell(synth_dir).samples)
    folds = make_split(kind, keys, seed=1)
    assert len(folds) == 5
    seen = [i for f in folds for i in f.test_ids]
    assert sorted(seen) == sorted(k.image_id for k in keys)
    if kind == "object":
        obj = {k.image_id: k.object_id for k in keys}
        for f in folds:
            test_objects = {obj[i] for i in f.test_ids}
            train_objects = {obj[k.image_id] for k in keys if k.image_id not in f.test_ids}
            assert not test_objects & train_objects


def test_object_split_on_the_real_sample(cornell_sample: Path) -> None:
    keys = keys_of(read_cornell(cornell_sample).samples)
    folds = make_split(SplitKind.OBJECT, keys)
    obj = {k.image_id: k.object_id for k in keys}
    for f in folds:
        assert not {obj[i] for i in f.test_ids} & {obj[k.image_id] for k in keys if not f.is_test(k.image_id)}


def test_shape_split_keeps_classes_apart(synth_dir: Path) -> None:
    keys = keys_of(read_cornell(synth_dir).samples)
    folds = make_split(SplitKind.SHAPE, keys, shape_order())
    assert len(folds) == 2
    shape = {k.image_id: k.shape_class for k in keys}
    for f in folds:
        test = {shape[i] for i in f.test_ids}
        train = {shape[k.image_id] for k in keys if not f.is_test(k.image_id)}
        assert test and train and not test & train
        assert 0.1 <= len(f.test_ids) / len(keys) <= 0.3
    # The reversed walk tests on the other end of the class order.
    assert not folds[0].test_ids & folds[1].test_ids


def test_splits_refuse_what_they_cannot_do() -> None:
    keys = [ImageKey(1, None, None), ImageKey(2, None, None)]
    with pytest.raises(DatasetError, match="needs an object id"):
        make_split("object", keys)
    with pytest.raises(DatasetError, match="not in the class order"):
        make_split("shape", [ImageKey(1, 1, "blob"), ImageKey(2, 2, "round")], ["round"])


# --- preprocessing and augmentation --------------------------------------------------------------------


def test_augmented_rectangles_land_where_the_pixels_go() -> None:
    rng = np.random.default_rng(0)
    pre = PreprocessConfig()
    aug = AugmentConfig()
    for _ in range(6):
        g = Grasp(
            rng.uniform(250, 390),
            rng.uniform(180, 300),
            rng.uniform(-1.5, 1.5),
            rng.uniform(20, 40),
            rng.uniform(40, 90),
        )
        image = np.zeros((480, 640, 3), np.uint8)
        cv2.fillPoly(image, [np.round(g.corners() * 16).astype(np.int32)], (255, 255, 255), shift=4)
        augment = random_augmentation(rng, aug, 640, 480)
        to_input = pre.to_input(640, 480, augment)
        warped = warp_image(image, to_input, pre.input_px)[:, :, 0] >= 128
        expected = np.zeros((pre.input_px, pre.input_px), np.uint8)
        moved = to_input.apply_grasp(g)
        cv2.fillPoly(expected, [np.round(moved.corners() * 16).astype(np.int32)], 1, shift=4)
        inter = (warped & (expected > 0)).sum()
        union = (warped | (expected > 0)).sum()
        assert inter / union > 0.9
        # The map transform is the input transform scaled to the map.
        to_map = pre.to_map(640, 480, augment)
        assert np.allclose((to_map.apply(g.centre) + 0.5) * 2 - 0.5, to_input.apply(g.centre), atol=1e-9)


def test_augmentation_stays_in_its_ranges() -> None:
    rng = np.random.default_rng(1)
    cfg = AugmentConfig()
    for _ in range(50):
        t = random_augmentation(rng, cfg, 640, 480)
        assert 0.9 <= t.scale <= 1.1
        angle = math.degrees(math.atan2(-t.a21, t.a11))
        assert -60 <= angle <= 60
        # The image centre moves by the translation only.
        assert np.all(np.abs(t.apply([319.5, 239.5]) - [319.5, 239.5]) <= 20 + 1e-9)


# --- Cornell as MCAP ----------------------------------------------------------------------------------


def test_directory_to_mcap_to_samples_synthetic(synth_dir: Path, tmp_path: Path) -> None:
    ds = read_cornell(synth_dir)
    out = tmp_path / "synth.mcap"
    assert write_cornell_mcap(ds, out) == len(ds.samples)
    same_samples(ds.samples, read_cornell_mcap(out).samples)
    same_samples(ds.samples, load_dataset(out).samples)
    again = tmp_path / "again.mcap"
    write_cornell_mcap(read_cornell(synth_dir), again)
    assert out.read_bytes() == again.read_bytes()
    with pytest.raises(OutputError, match="already exists"):
        write_cornell_mcap(ds, out)


def test_directory_to_mcap_to_samples_real(cornell_sample: Path, tmp_path: Path) -> None:
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from mcap.reader import make_reader

    from graspbag.datasets.cornell_mcap import DEPTH_TOPIC

    ds = read_cornell(cornell_sample)
    out = tmp_path / "cornell.mcap"
    result = CliRunner().invoke(cli, ["convert", "cornell", str(cornell_sample), "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert "50 images (folders layout), 233 positive and 145 negative rectangles" in result.output
    same_samples(ds.samples, read_cornell_mcap(out).samples)
    stamps: dict[str, list[int]] = {IMAGE_TOPIC: [], ANNOTATION_TOPIC: [], LABEL_TOPIC: [], DEPTH_TOPIC: []}
    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        assert {c.topic: c.message_encoding for c in summary.channels.values()} == {
            IMAGE_TOPIC: "protobuf",
            ANNOTATION_TOPIC: "protobuf",
            LABEL_TOPIC: "json",
            DEPTH_TOPIC: "protobuf",  # the sample's pcdNNNNd.tiff, 32FC1 metres
        }
        assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
        for _s, channel, message in reader.iter_messages():
            if channel.topic == IMAGE_TOPIC:
                img = CompressedImage.FromString(message.data)
                assert img.format == "png" and img.data[:8] == b"\x89PNG\r\n\x1a\n"
                stamps[channel.topic].append(img.timestamp.seconds * 10**9 + img.timestamp.nanos)
            elif channel.topic == DEPTH_TOPIC:
                depth = RawImage.FromString(message.data)
                assert (depth.encoding, depth.width, depth.height, depth.step) == ("32FC1", 640, 480, 2560)
                stamps[channel.topic].append(depth.timestamp.seconds * 10**9 + depth.timestamp.nanos)
            elif channel.topic == ANNOTATION_TOPIC:
                ann = ImageAnnotations.FromString(message.data)
                assert {p.timestamp.ToNanoseconds() for p in ann.points} == {message.log_time}
                stamps[channel.topic].append(message.log_time)
            else:
                stamps[channel.topic].append(message.log_time)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert stamps[IMAGE_TOPIC] == stamps[ANNOTATION_TOPIC] == stamps[LABEL_TOPIC] == stamps[DEPTH_TOPIC]
    back = read_cornell_mcap(out).samples
    assert np.array_equal(back[0].read_depth(), ds.samples[0].read_depth())
    assert 0.5 < float(back[0].read_depth()[240, 320]) < 1.5  # metres, not millimetres: about 1.1 m
    assert set(meta) == {"graspbag.dataset", "graspbag.splits", "graspbag.overlays"}
    assert meta["graspbag.overlays"] == {ANNOTATION_TOPIC: IMAGE_TOPIC}
    assert {"image", "object", "shape"} <= set(meta["graspbag.splits"])
    again = CliRunner().invoke(cli, ["convert", "cornell", str(cornell_sample), "-o", str(out)])
    assert again.exit_code == 1 and "already exists; pass --force" in again.output


def test_cli_synth(tmp_path: Path) -> None:
    out = tmp_path / "s"
    result = CliRunner().invoke(
        cli, ["synth", str(out), "--objects-per-class", "1", "--views", "1", "--classes", "bar,disk"]
    )
    assert result.exit_code == 0, result.output
    assert "wrote 2 images of 2 objects (bar, disk)" in result.output
    bad = CliRunner().invoke(cli, ["synth", str(tmp_path / "t"), "--classes", "blob"])
    assert bad.exit_code == 1 and "unknown classes ['blob'] for the textured scene" in bad.output


def test_load_dataset_refuses_other_files(tmp_path: Path) -> None:
    junk = tmp_path / "x.mcap"
    junk.write_bytes(b"not an mcap at all")
    with pytest.raises(Exception, match="neither a directory nor an MCAP"):
        load_dataset(junk)
