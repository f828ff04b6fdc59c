"""Selection without leakage (nested object-wise cross-validation), co-training with mixed-in data, and
the image store that lets a training set of tens of thousands of images fit in memory."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from graspbag.cli.main import cli

from graspbag.datasets.cornell import GraspSample, ImageStore, read_cornell
from graspbag.datasets.splits import HALVES, INNER_FOLDS, ImageKey, SplitKind, make_split, nested_split
from graspbag.datasets.synth import SynthConfig, generate
from graspbag.errors import ConfigError, DatasetError
from graspbag.model.config import ALL_TRAIN, ESTIMATE
from graspbag.model.training import split_samples


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("nested") / "synth"
    generate(out, SynthConfig(objects_per_class=1, views=2, seed=9))  # 8 objects, 16 images
    return out


def _objects(samples: list[GraspSample], ids: frozenset[int] | set[int]) -> set[int | None]:
    return {s.object_id for s in samples if s.image_id in ids}


def test_nested_split_holds_half_the_objects_out_of_every_inner_fold(data: Path) -> None:
    samples = list(read_cornell(data).samples)
    keys = [ImageKey(s.image_id, s.object_id, s.shape_class) for s in samples]
    everything = {s.image_id for s in samples}
    halves = []
    for holdout in range(HALVES):
        held, inner = nested_split(keys, holdout)
        halves.append(held)
        rest = everything - held
        assert len(inner) == INNER_FOLDS
        assert set().union(*(f.test_ids for f in inner)) == rest  # the inner folds cover the rest once
        assert sum(len(f.test_ids) for f in inner) == len(rest)
        for k, fold in enumerate(inner):
            split = split_samples(samples, SplitKind.OBJECT, k, 0, holdout)
            train_ids = {s.image_id for s in split.train}
            test_ids = {s.image_id for s in split.test}
            assert test_ids == fold.test_ids
            assert not (train_ids | test_ids) & held  # the held-out half is neither trained nor tested
            assert not _objects(samples, train_ids) & _objects(samples, test_ids)
        final = split_samples(samples, SplitKind.OBJECT, ALL_TRAIN, 0, holdout)
        assert {s.image_id for s in final.train} == rest and final.test == []
        estimate = split_samples(samples, SplitKind.OBJECT, ESTIMATE, 0, holdout)
        assert {s.image_id for s in estimate.test} == held
        assert not _objects(samples, held) & _objects(samples, rest)  # whole objects are held out
    assert not halves[0] & halves[1] and halves[0] | halves[1] == everything


def test_the_real_samples_splits_are_the_documented_ones(cornell_sample: Path) -> None:
    """docs/real-model.md's folds: the 5-fold object-wise split is unchanged by nested CV
    (11/9/10/12/8 test images), and the halves hold 23 and 27 images, cut into 12/7/8 and 9/8/6."""
    samples = read_cornell(cornell_sample).samples
    keys = [ImageKey(s.image_id, s.object_id, s.shape_class) for s in samples]
    assert [len(f.test_ids) for f in make_split(SplitKind.OBJECT, keys)] == [11, 9, 10, 12, 8]
    for holdout, (held_images, inner) in enumerate([(23, [12, 7, 8]), (27, [9, 8, 6])]):
        held, folds = nested_split(keys, holdout)
        assert len(held) == held_images and [len(f.test_ids) for f in folds] == inner
        assert len({s.object_id for s in samples if s.image_id in held}) == 7


def test_nested_split_refuses_what_it_cannot_cut(data: Path) -> None:
    samples = list(read_cornell(data).samples)
    keys = [ImageKey(s.image_id, s.object_id, s.shape_class) for s in samples]
    with pytest.raises(DatasetError, match=r"held-out half must be in 0\.\.1"):
        nested_split(keys, 2)
    with pytest.raises(DatasetError, match="3 object-wise folds need as many objects; there are 1"):
        nested_split([k for k in keys if k.object_id in {keys[0].object_id, keys[2].object_id}], 0)
    with pytest.raises(ConfigError, match="inner folds outside half 1"):
        split_samples(samples, SplitKind.OBJECT, INNER_FOLDS, 0, 1)
    with pytest.raises(ConfigError, match="name it with --holdout"):
        split_samples(samples, SplitKind.OBJECT, ESTIMATE, 0)


def test_image_store_decodes_on_use_within_its_budget(data: Path) -> None:
    samples = list(read_cornell(data).samples)
    one = samples[0].read_image().nbytes
    store = ImageStore(samples, budget_bytes=3 * one)
    assert store.decoded == 0 and len(store) == len(samples)
    for s in samples[:2]:  # the size comes from the PNG header: nothing is decoded for it
        assert store.size(s.image_id) == (s.read_image().shape[1], s.read_image().shape[0])
    assert store.decoded == 0
    for s in samples:
        assert np.array_equal(store[s.image_id], s.read_image())
    assert store.decoded == 3  # the most recent three; the others are read again when asked
    first = samples[0].image_id
    assert np.array_equal(store[first], samples[0].read_image())
    assert store.decoded == 3


def _train(data: Path, out: Path, *extra: str) -> dict[str, Any]:
    args = ["train", str(data), "-o", str(out), "--backbone", "resnet18", "--encoder-stages", "3"]
    args += ["--input-px", "64", "--batch-size", "4", "--lr", "1e-5", "--device", "cpu", "--epochs", "1"]
    result = CliRunner().invoke(cli, [*args, "--copies", "1", *extra])
    assert result.exit_code == 0, result.output
    return dict(torch.load(out, weights_only=True)["provenance"])


@pytest.mark.slow
def test_co_training_draws_every_batch_from_both(data: Path, tmp_path: Path) -> None:
    """Every step's batch holds ``--mix-share`` of mixed-in images, each in turn; the epoch still counts
    the primary data's images."""
    from graspbag.model import training

    other = tmp_path / "other"
    generate(other, SynthConfig(objects_per_class=1, views=1, seed=4, scene="cornell"))
    steps: list[tuple[int, int]] = []
    real_step = training._Epochs._step

    def counting(self: training._Epochs, b: dict[str, Any], gen: torch.Generator) -> float:
        steps.append((len(b["pixels"]), self.mixed))
        return real_step(self, b, gen)

    training._Epochs._step = counting  # type: ignore[method-assign]
    try:
        prov = _train(data, tmp_path / "m.pt", "--split", "image", "--fold", "-1", "--mix", str(other))
    finally:
        training._Epochs._step = real_step  # type: ignore[method-assign]
    images = len(read_cornell(data).samples)
    assert prov["mix"] == str(other) and prov["mix_images"] == len(read_cornell(other).samples)
    assert prov["train_config"]["mix_share"] == 0.5
    assert steps == [(4, 2)] * (images // 2)  # 2 own + 2 mixed per batch of 4: 16 images, 8 steps


@pytest.mark.slow
def test_co_training_visits_each_mixed_image_before_repeating(data: Path) -> None:
    from graspbag.core.beliefmaps import BeliefMapConfig
    from graspbag.datasets.preprocess import AugmentConfig, PreprocessConfig
    from graspbag.model import training
    from graspbag.model.config import ModelConfig, TrainConfig

    samples = list(read_cornell(data).samples)
    store = ImageStore(samples)
    config = TrainConfig(batch_size=4, mix_share=0.25)
    pre = PreprocessConfig(input_px=64, map_px=32)
    maps = BeliefMapConfig(map_px=32)
    own = training._training_items(store, samples, config, pre, maps)
    one_copy = TrainConfig(batch_size=4, mix_share=0.25, augment=AugmentConfig(copies=1))
    mixed = training._training_items(store, samples[:5], one_copy, pre, maps)
    assert len(mixed) == 5
    net = torch.nn.Conv2d(3, 1, 1)
    run = training._Epochs(
        net,
        torch.optim.SGD(net.parameters(), lr=0.1),
        own,
        mixed,
        ModelConfig(),
        config,
        torch.device("cpu"),
        0,
        1,
        None,
    )
    drawn = [run._next_mixed() for _ in range(10)]
    assert all(len(d) == 1 for d in drawn)  # a quarter of 4
    flat = [i for d in drawn for i in d]
    assert sorted(flat[: len(mixed)]) == list(range(len(mixed)))  # every one once, then again
    assert sorted(flat[len(mixed) : 2 * len(mixed)]) == list(range(len(mixed)))


@pytest.mark.slow
def test_nested_models_are_measured_on_their_inner_folds_and_the_held_out_half(
    data: Path, tmp_path: Path
) -> None:
    runner = CliRunner()
    inner = []
    for k in range(INNER_FOLDS):
        prov = _train(data, tmp_path / f"i{k}.pt", "--split", "object", "--holdout", "1", "--fold", str(k))
        assert prov["holdout"] == 1 and prov["fold"] == k
        inner.append(tmp_path / f"i{k}.pt")
    models = [a for p in inner for a in ("--model", str(p))]
    result = runner.invoke(cli, ["evaluate", str(data), *models, "--fold", "all", "--device", "cpu"])
    assert result.exit_code == 0, result.output
    assert "| 0 |" in result.output and "| 2 |" in result.output and "| 3 |" not in result.output

    held, _ = nested_split(
        [ImageKey(s.image_id, s.object_id, s.shape_class) for s in read_cornell(data).samples], 1
    )
    prov = _train(data, tmp_path / "sel.pt", "--split", "object", "--holdout", "1", "--fold", "-1")
    assert prov["test_images"] == 0  # the held-out half is never looked at while training
    assert prov["train_images"] == len(read_cornell(data).samples) - len(held)
    result = runner.invoke(
        cli, ["evaluate", str(data), "--model", str(tmp_path / "sel.pt"), "--device", "cpu"]
    )
    assert result.exit_code == 0, result.output  # its own fold: the held-out half
    assert f"| estimate | {len(held)} |" in result.output

    # A model asked for what it was not trained for is used with a note; with several, one must fit.
    result = runner.invoke(
        cli, ["evaluate", str(data), "--model", str(inner[0]), "--holdout", "0", "--device", "cpu"]
    )
    assert result.exit_code == 0, result.output
    assert (
        "i0.pt was trained for the object-wise split fold 0 outside held-out half 1, not the object-wise "
        "split fold 0 outside held-out half 0: its test images may be training images"
    ) in result.output
    result = runner.invoke(cli, ["evaluate", str(data), *models, "--fold", "estimate", "--device", "cpu"])
    assert result.exit_code != 0
    assert "no --model was trained for the object-wise split fold -1 (all of it) outside held-out half 1" in (
        result.output
    )
    # A model trained on none of the data is measured fold by fold when the user says so.
    args = [
        "evaluate",
        str(data),
        "--model",
        str(inner[0]),
        "--holdout",
        "1",
        "--fold",
        "all",
        "--device",
        "cpu",
    ]
    result = runner.invoke(cli, [*args, "--every-fold"])
    assert result.exit_code == 0, result.output
    assert "| 0 |" in result.output and "| 2 |" in result.output
    result = runner.invoke(cli, [*args, "--every-fold", "--model", str(inner[1])])
    assert result.exit_code != 0 and "--every-fold evaluates one model on every fold" in result.output
    result = runner.invoke(
        cli, ["evaluate", str(data), "--oracle", "--split", "object", "--fold", "estimate"]
    )
    assert result.exit_code != 0 and "give --holdout" in result.output
