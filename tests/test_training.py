from __future__ import annotations

import json
from pathlib import Path

import click
import numpy as np
import pytest
import torch
from click.testing import CliRunner
from graspbag.cli.main import cli

from graspbag.datasets.cornell import read_cornell
from graspbag.datasets.synth import SynthConfig, generate
from graspbag.errors import ConfigError
from graspbag.model.checkpoint import load_checkpoint
from graspbag.model.precision import cpu_bf16

pytestmark = pytest.mark.slow  #: model training / worker processes

TINY_ARGS = [
    "--backbone",
    "resnet18",
    "--encoder-stages",
    "3",
    "--input-px",
    "64",
    "--batch-size",
    "4",
    "--lr",
    "1e-5",
    "--device",
    "cpu",
]


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("tiny") / "synth"
    generate(out, SynthConfig(objects_per_class=1, views=2, seed=5))
    return out


def test_train_resume_and_evaluate(tiny_data: Path, tmp_path: Path) -> None:
    ckpt = tmp_path / "m.pt"
    runner = CliRunner()
    args = [
        "train",
        str(tiny_data),
        "-o",
        str(ckpt),
        "--split",
        "image",
        "--fold",
        "1",
        "-M",
        "3",
        "--epochs",
        "1",
        "--max-steps",
        "3",
        *TINY_ARGS,
    ]
    result = runner.invoke(cli, args)
    assert result.exit_code == 0, result.output
    assert "epoch 1/1: train loss" in result.output
    first = load_checkpoint(ckpt)
    assert first.config.hypotheses == 3
    prov = first.provenance
    assert (prov["split"], prov["fold"], prov["epochs"], prov["train_images"] + prov["test_images"]) == (
        "image",
        1,
        1,
        16,
    )
    assert first.training_state is not None and first.training_state["epoch"] == 1

    again = runner.invoke(cli, args)
    assert again.exit_code == 1 and "already exists" in again.output

    resumed = runner.invoke(
        cli, [*args[: -len(TINY_ARGS)], *TINY_ARGS, "--resume", str(ckpt), "--epochs", "2"]
    )
    assert resumed.exit_code == 0, resumed.output
    assert "epoch 2/2" in resumed.output and "epoch 1/" not in resumed.output
    assert load_checkpoint(ckpt).provenance["epochs"] == 2
    assert not torch.equal(load_checkpoint(ckpt).state_dict["heads.weight"], first.state_dict["heads.weight"])

    out = tmp_path / "eval.json"
    ev = runner.invoke(
        cli,
        [
            "evaluate",
            str(tiny_data),
            "--model",
            str(ckpt),
            "--json",
            str(out),
            "--device",
            "cpu",
            "--figures",
            str(tmp_path / "figs"),
            "--figures-count",
            str(prov["test_images"]),
            "--mcap",
            str(tmp_path / "eval.mcap"),
        ],
    )
    assert ev.exit_code == 0, ev.output
    report = json.loads(out.read_text())
    assert report["split"] == "image" and report["mode"] == "model"
    fold = report["folds"][0]
    assert fold["fold"] == 1 and fold["images"] == prov["test_images"]
    # The figures against the per-image records the evaluation MCAP carries (one per test image).
    from graspbag.io.outputs import records

    images = [r["hypotheses"] for _, _, r in records(tmp_path / "eval.mcap", "graspbag.EvalResult")]
    assert len(images) == prov["test_images"]
    assert fold["top1"] == pytest.approx(np.mean([h[0]["correct"] and h[0]["valid"] for h in images]))
    assert fold["lower"] == pytest.approx(np.mean([x["correct"] for h in images for x in h]))
    assert fold["upper"] == pytest.approx(np.mean([any(x["correct"] for x in h) for h in images]))
    assert report["mean"]["top1"] == fold["top1"]
    assert len(list((tmp_path / "figs" / "fold1").glob("*.png"))) == prov["test_images"]

    wrong_fold = runner.invoke(cli, ["evaluate", str(tiny_data), "--model", str(ckpt), "--fold", "all"])
    assert (
        wrong_fold.exit_code == 1
        and "no --model was trained for the image-wise split fold 0" in wrong_fold.output
    )


def test_single_hypothesis_baseline_trains(tiny_data: Path, tmp_path: Path) -> None:
    ckpt = tmp_path / "m1.pt"
    result = CliRunner().invoke(
        cli,
        [
            "train",
            str(tiny_data),
            "-o",
            str(ckpt),
            "--split",
            "shape",
            "-M",
            "1",
            "--epochs",
            "1",
            "--max-steps",
            "2",
            "--precision",
            "bf16",
            *TINY_ARGS,
        ],
    )
    if not cpu_bf16().ok:  # this CPU has no bf16 convolutions: a usage error before anything is made
        assert result.exit_code == 2 and cpu_bf16().reason in result.output, result.output
        assert not ckpt.exists()
        return
    assert result.exit_code == 0, result.output
    assert "batch 4 per process x 1" in result.output
    assert load_checkpoint(ckpt).config.hypotheses == 1


def test_oracle_on_synthetic_data(tiny_data: Path, tmp_path: Path) -> None:
    out = tmp_path / "oracle.json"
    result = CliRunner().invoke(
        cli, ["evaluate", "--oracle", str(tiny_data), "--split", "shape", "--json", str(out)]
    )
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert report["mode"] == "oracle" and len(report["folds"]) == 2
    assert report["mean"]["upper"] == 1.0 and report["mean"]["top1"] >= 0.95


def test_oracle_on_the_real_sample(cornell_sample: Path, tmp_path: Path) -> None:
    out = tmp_path / "oracle.json"
    result = CliRunner().invoke(
        cli, ["evaluate", "--oracle", str(cornell_sample), "--split", "object", "--json", str(out)]
    )
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert report["mean"]["images"] == 50 and report["mean"]["top1"] == 1.0 and report["mean"]["lower"] == 1.0
    trip = report["oracle_roundtrip"]
    assert trip["rectangles"] == 233 and trip["no_grasp"] == 0
    assert trip["share_iou_0.8_angle_5deg"] >= 0.99 and trip["iou_median"] > 0.95
    assert "oracle round trip of 233 positives" in result.output


def test_train_refuses_bad_folds(tiny_data: Path, tmp_path: Path) -> None:
    result = CliRunner().invoke(
        cli,
        [
            "train",
            str(tiny_data),
            "-o",
            str(tmp_path / "x.pt"),
            "--split",
            "shape",
            "--fold",
            "3",
            *TINY_ARGS,
        ],
    )
    assert result.exit_code == 1 and "--fold must be in 0..1 for the shape-wise split" in result.output


def test_data_parallel_under_torchrun(tiny_data: Path, tmp_path: Path) -> None:
    """The same command, two processes (gloo on the CPU): gradients averaged, rank 0 writes."""
    import shutil
    import subprocess

    if shutil.which("torchrun") is None:
        pytest.skip("torchrun is not on PATH")
    ckpt = tmp_path / "ddp.pt"
    cmd = [
        "torchrun",
        "--nproc-per-node",
        "2",
        "-m",
        "graspbag.cli.main",
        "train",
        str(tiny_data),
        "-o",
        str(ckpt),
        "-M",
        "2",
        "--epochs",
        "1",
        "--max-steps",
        "2",
        *TINY_ARGS,
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.count("wrote ") == 1 and "per process x 2" in done.stdout
    assert load_checkpoint(ckpt).provenance["world_size"] == 2


def test_init_copies_every_matching_tensor_and_refreshes_other_heads(tmp_path: Path) -> None:
    from graspbag.model.checkpoint import load_checkpoint, save_checkpoint
    from graspbag.model.config import ModelConfig
    from graspbag.model.network import Fcrn
    from graspbag.model.training import init_from

    torch.manual_seed(1)
    donor = Fcrn(ModelConfig(backbone="resnet18", encoder_stages=3, hypotheses=5, input_px=64))
    ckpt = load_checkpoint(save_checkpoint(tmp_path / "donor.pt", donor, {}))
    torch.manual_seed(2)
    single = Fcrn(ModelConfig(backbone="resnet18", encoder_stages=3, hypotheses=1, input_px=64))
    note = init_from(single, ckpt, "donor.pt")
    own, theirs = single.state_dict(), donor.state_dict()
    assert all(torch.equal(own[k], theirs[k]) for k in own if not k.startswith("heads."))
    assert own["heads.weight"].shape[0] == 1 and "of" in note
    with pytest.raises(ConfigError, match="its encoder does not fit"):
        init_from(
            Fcrn(ModelConfig(backbone="resnet34", encoder_stages=3, hypotheses=5, input_px=64)),
            ckpt,
            "donor.pt",
        )


def test_flips_and_colour_jitter_keep_grasps_on_the_object() -> None:
    from graspbag.core.grasp import Grasp
    from graspbag.datasets.preprocess import (
        AugmentConfig,
        Photometric,
        random_augmentation,
        random_photometric,
    )

    rng = np.random.default_rng(0)
    config = AugmentConfig(flip=True, brightness=0.3, contrast=0.3, saturation=0.3, blur=0.5)
    dets = []
    for _ in range(40):
        t = random_augmentation(rng, config, 640, 480)
        dets.append(np.linalg.det(t.matrix[:, :2]))
        g = Grasp(300, 200, 0.4, 20, 60)
        moved = t.apply_grasp(g)
        assert abs(moved.w_px - 60 * abs(dets[-1]) ** 0.5) < 1e-6  # widths scale, never change shape
    assert min(dets) < 0 < max(dets)  # some copies are mirrored
    pixels = (np.arange(3 * 16 * 16) % 251).astype(np.uint8).reshape(3, 16, 16)
    assert np.array_equal(Photometric().apply(pixels), pixels)
    darker = Photometric(brightness=0.5).apply(pixels)
    assert abs(darker.astype(float).mean() - pixels.mean() / 2) < 1
    jitters = [random_photometric(rng, config) for _ in range(50)]
    assert any(j.blur_sigma_px > 0 for j in jitters) and any(j.blur_sigma_px == 0 for j in jitters)


def test_a_final_model_trains_on_every_image(tmp_path: Path) -> None:
    from graspbag.datasets.splits import SplitKind
    from graspbag.model.config import ALL_TRAIN
    from graspbag.model.training import split_samples

    data = tmp_path / "synth"
    generate(data, SynthConfig(objects_per_class=1, views=2, seed=3, classes=("bar", "disk")))
    samples = read_cornell(data).samples
    split = split_samples(samples, SplitKind.OBJECT, ALL_TRAIN, 0)
    assert len(split.train) == len(samples) and split.test == []


def test_training_learns_one_image_to_the_metric(tmp_path: Path) -> None:
    """Training is shown to learn: a tiny model trained on one image (no augmentation) ends with its
    top-1 grasp correct under the rectangle metric, and a loss a small fraction of its first."""
    from graspbag.datasets.preprocess import AugmentConfig
    from graspbag.model.config import ModelConfig, TrainConfig
    from graspbag.model.inference import Predictor
    from graspbag.model.training import StepEvent, train
    from graspbag.review.evaluation import evaluate_model

    data = tmp_path / "one"
    generate(data, SynthConfig(objects_per_class=1, views=1, seed=11))
    for f in (data / "01").iterdir():
        if not f.name.startswith("pcd0100"):
            f.unlink()
    losses: list[float] = []
    config = TrainConfig(
        fold=-1,
        epochs=1000,
        batch_size=1,
        optimizer="adam",
        lr=1e-3,
        weight_decay=0.0,
        augment=AugmentConfig(copies=1, max_rotation_deg=0, max_translation_px=0, min_scale=1, max_scale=1),
        device="cpu",
        max_steps=120,
    )
    # 128 px in, 64 px maps (the demo model's size): at 32 px the two plates' blobs merge into one
    model = ModelConfig(backbone="resnet18", encoder_stages=3, hypotheses=1, input_px=128)
    train(
        data,
        tmp_path / "m.pt",
        model,
        config,
        callback=lambda e: losses.append(e.loss) if isinstance(e, StepEvent) else None,
    )
    ckpt = load_checkpoint(tmp_path / "m.pt")
    [sample] = read_cornell(data).samples
    [result] = evaluate_model(Predictor(ckpt.build(), torch.device("cpu")), [sample], ckpt.preprocess())
    assert len(losses) == 120 and min(losses[-10:]) < 0.2 * losses[0], (losses[0], losses[-10:])
    assert result.correct[0], result.hypotheses[0]


def test_train_options_default_to_the_configurations() -> None:
    """``graspbag train`` with no option trains what ModelConfig, TrainConfig and AugmentConfig say."""
    from graspbag.cli.model import train

    from graspbag.datasets.preprocess import AugmentConfig
    from graspbag.model.config import ModelConfig, TrainConfig

    # get_default: the value an unset option takes (click 8.5 reports an unset flag's .default as a
    # sentinel, not False)
    ctx = click.Context(train)
    defaults = {p.name: p.get_default(ctx) for p in train.params}
    model, training, augment = ModelConfig(), TrainConfig(), AugmentConfig()
    expected = {
        "backbone": model.backbone, "encoder_stages": str(model.encoder_stages),
        "hypotheses": model.hypotheses, "input_px": model.input_px, "dropout": model.dropout,
        "split": training.split.value, "fold": training.fold, "epochs": training.epochs,
        "batch_size": training.batch_size, "optimizer": training.optimizer, "lr": training.lr,
        "momentum": training.momentum, "weight_decay": training.weight_decay,
        "sigma_across": training.sigma_across_px, "seed": training.seed, "workers": training.workers,
        "max_steps": training.max_steps, "copies": augment.copies, "rotation": augment.max_rotation_deg,
        "flip": augment.flip, "brightness": augment.brightness, "contrast": augment.contrast,
        "saturation": augment.saturation, "blur": augment.blur, "holdout": training.holdout,
        "mix_share": training.mix_share,
    }  # fmt: skip
    assert {k: defaults[k] for k in expected} == expected
