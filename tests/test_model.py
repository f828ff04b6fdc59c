from __future__ import annotations

from pathlib import Path

import pytest
import torch

from graspbag.errors import CheckpointError, ConfigError
from graspbag.model.checkpoint import load_checkpoint, save_checkpoint
from graspbag.model.config import ModelConfig
from graspbag.model.network import (
    FastUpConv,
    Fcrn,
    NaiveUpConv,
    UpProjection,
    load_backbone_weights,
    unpool2x,
)

TINY = ModelConfig(backbone="resnet18", encoder_stages=3, hypotheses=3, input_px=64, dropout=0.0)


def test_unpool_puts_values_top_left() -> None:
    x = torch.arange(4.0).view(1, 1, 2, 2)
    u = unpool2x(x)
    assert u.shape == (1, 1, 4, 4)
    assert u[0, 0].tolist() == [[0, 0, 1, 0], [0, 0, 0, 0], [2, 0, 3, 0], [0, 0, 0, 0]]


@pytest.mark.parametrize(("h", "w"), [(5, 7), (8, 8), (1, 3)])
def test_fast_upconv_equals_unpool_plus_5x5_at_every_subpixel(h: int, w: int) -> None:
    torch.manual_seed(0)
    naive = NaiveUpConv(6, 4, bias=True)
    fast = FastUpConv(6, 4, bias=True)
    fast.load_from_5x5(naive.conv.weight, naive.conv.bias)
    x = torch.randn(3, 6, h, w)
    slow, quick = naive(x), fast(x)
    assert quick.shape == slow.shape == (3, 4, 2 * h, 2 * w)
    for a in (0, 1):
        for b in (0, 1):
            assert torch.allclose(quick[:, :, a::2, b::2], slow[:, :, a::2, b::2], atol=1e-5), (a, b)


def test_fast_upconv_has_a_quarter_of_the_multiplications() -> None:
    fast, naive = FastUpConv(8, 8), NaiveUpConv(8, 8)
    taps_fast = sum(getattr(fast, k).weight[0, 0].numel() for k in "abcd")  # per output pixel quadruple
    taps_naive = 4 * naive.conv.weight[0, 0].numel()
    assert taps_fast / taps_naive == pytest.approx(0.25)


def test_up_projection_fast_and_naive_agree() -> None:
    torch.manual_seed(1)
    slow = UpProjection(8, 4, fast=False).eval()
    quick = UpProjection(8, 4, fast=True).eval()
    state = slow.state_dict()
    for name in ("up1", "up_skip"):
        getattr(quick, name).load_from_5x5(state[f"{name}.conv.weight"])
    for k, v in state.items():
        if not k.startswith(("up1.", "up_skip.")):
            quick.state_dict()[k].copy_(v)
    x = torch.randn(2, 8, 6, 6)
    assert torch.allclose(quick(x), slow(x), atol=1e-5)


@pytest.mark.parametrize(
    ("config", "shape"),
    [(TINY, (2, 3, 32, 32)), (ModelConfig(backbone="resnet18", hypotheses=1, input_px=64), (2, 1, 32, 32))],
)
def test_maps_come_out_at_half_resolution(config: ModelConfig, shape: tuple[int, ...]) -> None:
    model = Fcrn(config).eval()
    with torch.no_grad():
        out = model(torch.rand(2, 3, config.input_px, config.input_px) * 255)
    assert tuple(out.maps.shape) == shape


def test_paper_configuration_shapes() -> None:
    cfg = ModelConfig()  # resnet50, 4 stages, 1024 -> 512 -> 256 -> 128 -> 64
    model = Fcrn(cfg)
    assert cfg.encoder_channels == 2048 and cfg.map_px == 128
    assert model.bottleneck[0].out_channels == 1024
    assert [b.up1.a.out_channels for b in model.decoder] == [512, 256, 128, 64]  # type: ignore[union-attr]
    assert model.heads.in_channels == 64 and model.heads.out_channels == cfg.hypotheses


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match="backbone"):
        ModelConfig(backbone="vgg16")
    with pytest.raises(ConfigError, match="multiple of 32"):
        ModelConfig(input_px=100)
    with pytest.raises(ConfigError, match="hypotheses"):
        ModelConfig(hypotheses=0)


def test_an_exported_copy_keeps_no_path_of_the_machine_that_trained_it(tmp_path: Path) -> None:
    """Data, mixed data and initialisation are named by their file names in a copy for shipping (the
    initialisation's sha256 stays); the source keeps its paths."""
    from graspbag.model.checkpoint import export_checkpoint

    provenance = {
        "data": "../shared/data/cornell-sample",
        "mix": "/tmp/synth/",
        "init": "/tmp/gb-in/lite0-synth.pt (sha256 21c9efc14a27): 278 of 278 tensors",
    }
    src = save_checkpoint(tmp_path / "m.pt", Fcrn(TINY), provenance)
    copy = load_checkpoint(export_checkpoint(src, tmp_path / "copy.pt")).provenance
    assert (copy["data"], copy["mix"]) == ("cornell-sample", "synth")
    assert copy["init"] == "lite0-synth.pt (sha256 21c9efc14a27): 278 of 278 tensors"
    assert load_checkpoint(src).provenance["data"] == provenance["data"]


def test_checkpoint_round_trip_and_strictness(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = Fcrn(TINY)
    path = save_checkpoint(tmp_path / "m.pt", model, {"data": "x", "split": "image", "fold": 0})
    ckpt = load_checkpoint(path)
    assert ckpt.config == TINY and ckpt.provenance["fold"] == 0 and len(ckpt.sha256) == 64
    rebuilt = ckpt.build()
    x = torch.rand(1, 3, 64, 64) * 255
    with torch.no_grad():
        assert torch.equal(rebuilt(x).maps, model.eval()(x).maps)
    # Keys and shapes are checked strictly, with a readable report.
    state = dict(ckpt.state_dict)
    state.pop("heads.bias")
    state["extra.weight"] = torch.zeros(1)
    state["heads.weight"] = torch.zeros(7, 16, 3, 3)
    bad = type(ckpt)(ckpt.config, state)
    with pytest.raises(
        CheckpointError,
        match=r"1 missing keys \(e.g. heads.bias\).*1 unexpected keys.*shape mismatches \(e.g. heads.weight",
    ):
        bad.build()


def test_half_precision_checkpoint_loads(tmp_path: Path) -> None:
    model = Fcrn(TINY)
    path = save_checkpoint(tmp_path / "h.pt", model, {}, half=True)
    assert load_checkpoint(path).state_dict["heads.weight"].dtype == torch.float16
    assert load_checkpoint(path).build().heads.weight.dtype == torch.float32


def test_not_a_checkpoint(tmp_path: Path) -> None:
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"hello, I am not a checkpoint")
    with pytest.raises(CheckpointError, match=r"junk\.pt: not a graspbag checkpoint"):
        load_checkpoint(junk)
    other = tmp_path / "state.pt"
    torch.save({"weight": torch.zeros(1)}, other)
    with pytest.raises(CheckpointError, match="no 'graspbag-checkpoint' header"):
        load_checkpoint(other)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")


def test_pickled_code_is_never_executed(tmp_path: Path) -> None:
    class Boom:
        def __reduce__(self) -> tuple[object, tuple[str]]:
            return (print, ("pickled code ran",))

    evil = tmp_path / "evil.pt"
    torch.save({"format": "graspbag-checkpoint", "payload": Boom()}, evil)
    with pytest.raises(CheckpointError, match="not a graspbag checkpoint"):
        load_checkpoint(evil)


def test_backbone_weights_load_from_a_torchvision_state_dict() -> None:
    import torchvision

    source = torchvision.models.resnet18(weights=None)
    model = Fcrn(TINY)
    unused = load_backbone_weights(model, source.state_dict())
    assert any(k.startswith("layer4") for k in unused) and "fc.weight" in unused
    assert torch.equal(model.encoder[0].weight, source.conv1.weight)  # type: ignore[arg-type]
    with pytest.raises(CheckpointError, match="do not fit resnet18"):
        load_backbone_weights(model, torchvision.models.resnet34(weights=None).state_dict())
