"""Checkpoints: one file with a format version, the model config, training provenance and the tensors.

Saved with ``torch.save`` of plain containers and tensors only, and loaded with
``torch.load(weights_only=True)``, so loading never executes pickled code. Loading is strict and says
which keys are missing or unexpected and which shapes differ.
"""

from __future__ import annotations

import hashlib
import io
import re
import warnings
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch

from graspbag import __version__
from graspbag.core.beliefmaps import SIGMA_ACROSS_PX, BeliefMapConfig
from graspbag.core.learned import LearnedRanker
from graspbag.core.ranking import NO_LEARNED_RANKING, RankingConfig, Score
from graspbag.core.transforms import STANDARD_CROP_PX, Affine
from graspbag.datasets.preprocess import PreprocessConfig
from graspbag.errors import CheckpointError, ConfigError
from graspbag.io.files import write_atomic
from graspbag.model.config import ModelConfig, Precision
from graspbag.model.network import Fcrn

FORMAT = "graspbag-checkpoint"
VERSION = 1


@dataclass(frozen=True, slots=True)
class TrainedWith:
    """What inference must reproduce from training, read from the provenance in one place (typed,
    with the defaults of checkpoints written before a field existed)."""

    crop_px: int = STANDARD_CROP_PX  #: the training crop, in pixels of a 480-row image
    sigma_across_px: float = SIGMA_ACROSS_PX  #: belief-map sigma across the plate, map pixels
    max_opening_px: float | None = None  #: the widest grasp to accept, pixels at the crop's scale
    widest_positive_px: float | None = None  #: the widest training positive, same pixels
    #: the inference the model was measured with: test-time transforms whose M x N hypotheses are
    #: ranked together (``graspbag export --tta``; 1: the single pass)
    tta: int = 1
    #: its inference refits a frame with no grasp about each map's peak (RankingConfig.refit_no_grasp)
    refit_no_grasp: bool = False

    @staticmethod
    def of(provenance: dict[str, Any]) -> TrainedWith:
        pre = provenance.get("preprocess", {})
        opening = provenance.get("max_opening_px")
        widest = provenance.get("widest_positive_px")
        return TrainedWith(
            crop_px=int(pre.get("crop_px", STANDARD_CROP_PX)),
            sigma_across_px=float(pre.get("sigma_across_px", SIGMA_ACROSS_PX)),
            max_opening_px=None if opening is None else float(opening),
            widest_positive_px=None if widest is None else float(widest),
            tta=int(provenance.get("inference", {}).get("tta", 1)),
            refit_no_grasp=bool(provenance.get("inference", {}).get("refit_no_grasp", False)),
        )


@dataclass(frozen=True)
class Checkpoint:
    config: ModelConfig
    state_dict: dict[str, torch.Tensor]
    provenance: dict[str, Any] = field(default_factory=dict)
    training_state: dict[str, Any] | None = None  #: optimizer, epoch, rng: for --resume
    sha256: str = ""
    #: the int8 network as OpenVINO IR, ``{"xml": bytes, "bin": bytes}`` (``graspbag export --int8``)
    int8_openvino: dict[str, bytes] | None = None
    #: the file holds an int8 network of the torch FX flow graspbag no longer runs
    int8_retired: bool = False

    @property
    def trained_with(self) -> TrainedWith:
        return TrainedWith.of(self.provenance)

    @property
    def learned_ranking(self) -> LearnedRanker | None:
        """The learned score's regression this model carries (``graspbag export --learn-ranking``)."""
        record = self.provenance.get("learned_ranking")
        return None if record is None else LearnedRanker.from_dict(record)

    def ranking(self, base: RankingConfig, max_opening_px: float | None = None) -> RankingConfig:
        """``base`` with what this model was trained with: the template's sigma across, the too-wide
        gate (``max_opening_px`` overrides the stored one; pixels at the crop's scale), its learned
        ranking and, where ``base`` leaves it open, its refit of frames with no grasp; a ConfigError
        when ``base`` asks for the learned score and the model has none."""
        t = self.trained_with
        opening = max_opening_px if max_opening_px is not None else t.max_opening_px
        learned = self.learned_ranking
        if base.score is Score.LEARNED and learned is None:
            raise ConfigError(f"{self.provenance.get('label') or 'this model'}: {NO_LEARNED_RANKING}")
        return replace(
            base,
            template_sigma_across_px=t.sigma_across_px,
            max_opening_px=None if opening is None else opening * self.config.map_px / t.crop_px,
            learned=learned,
            refit_no_grasp=t.refit_no_grasp if base.refit_no_grasp is None else base.refit_no_grasp,
        )

    def preprocess(self) -> PreprocessConfig:
        """The crop and sizes this model was trained with: what training, evaluation and runs feed it."""
        return PreprocessConfig(
            crop_px=self.trained_with.crop_px, input_px=self.config.input_px, map_px=self.config.map_px
        )

    def belief_maps(self) -> BeliefMapConfig:
        """The belief maps this model was trained to produce."""
        pre = self.preprocess()
        return BeliefMapConfig(
            map_px=pre.map_px, crop_px=pre.crop_px, sigma_across_px=self.trained_with.sigma_across_px
        )

    def build_for(self, precision: Precision | str, engine: str = "fused", streams: int = 1) -> Any:
        """The network to run at ``precision`` with ``engine``: the int8 network this checkpoint carries
        (int8: an OpenVINO network), the float one in OpenVINO or onnxruntime (``openvino``,
        ``onnxruntime``: converted once, cached), else the float modules (:meth:`build`) for the torch
        engines. ``streams``: an OpenVINO network's batches at once (its throughput mode)."""
        if Precision(precision) is not Precision.INT8:
            if engine == "onnxruntime":
                from graspbag.model import onnxruntime_engine

                onnxruntime_engine.check(precision)
                return onnxruntime_engine.Network(onnxruntime_engine.cached_graph(self))
            if engine != "openvino":
                return self.build()
            from graspbag.model import openvino_engine

            openvino_engine.check(precision)
            return openvino_engine.Network(openvino_engine.cached(self), precision, streams=streams)
        if self.int8_openvino is None:
            retired = (
                " (it holds an int8 network of torch's FX flow, which graspbag no longer runs: OpenVINO's "
                "int8 is faster at the same quality)"
                if self.int8_retired
                else ""
            )
            raise CheckpointError(
                f"this checkpoint has no int8 network{retired}: make one with "
                "graspbag export CKPT -o CKPT-int8.pt --int8 --calibrate DATA"
            )
        from graspbag.model import openvino_engine

        openvino_engine.check(Precision.INT8)
        return openvino_engine.Network(
            openvino_engine.from_bytes(self.int8_openvino), Precision.INT8, streams=streams
        )

    def build(self, device: str | torch.device = "cpu") -> Fcrn:
        """The network with these weights, strictly loaded, in eval mode."""
        model = Fcrn(self.config)
        load_strict(model, self.state_dict)
        return model.to(device).eval()


def load_strict(model: torch.nn.Module, state: dict[str, torch.Tensor], source: str = "checkpoint") -> None:
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [
        f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
        for k in sorted(set(own) & set(state))
        if tuple(own[k].shape) != tuple(state[k].shape)
    ]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"{len(missing)} missing keys (e.g. {', '.join(missing[:3])})")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected keys (e.g. {', '.join(unexpected[:3])})")
        if shapes:
            parts.append(f"{len(shapes)} shape mismatches (e.g. {'; '.join(shapes[:3])})")
        raise CheckpointError(f"{source}: the weights do not fit the model config: " + "; ".join(parts))
    model.load_state_dict({k: v.to(own[k].dtype) for k, v in state.items()})


def save_checkpoint(
    path: str | Path,
    model: Fcrn,
    provenance: dict[str, Any],
    training_state: dict[str, Any] | None = None,
    half: bool = False,
    int8_openvino: dict[str, bytes] | None = None,
) -> Path:
    """Write a checkpoint atomically (temporary file, then rename). ``half`` stores floats as fp16;
    ``int8_openvino`` is the int8 network as OpenVINO IR (:mod:`graspbag.model.openvino_engine`)."""
    p = Path(path)
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    if half:
        state = {k: v.half() if v.is_floating_point() else v for k, v in state.items()}
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "graspbag_version": __version__,
        "config": model.config.as_dict(),
        "provenance": provenance,
        "state_dict": state,
        "training_state": training_state,
    }
    if int8_openvino is not None:
        payload["int8_openvino"] = dict(int8_openvino)
    buffer = io.BytesIO()  # serialised first: a full disk is then one OSError of one write
    torch.save(payload, buffer)
    return write_atomic(p, buffer.getvalue(), "checkpoint")


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def load_model(path: str | Path) -> Any:
    """A graspbag checkpoint, or an ``.onnx`` quality-map model (GG-CNN / GR-ConvNet convention:
    :class:`graspbag.model.graspmaps.QualityMapModel`); either fails with a :class:`CheckpointError`."""
    p = Path(path)
    if p.suffix.lower() == ".onnx":
        from graspbag.model.graspmaps import load_quality_map_model

        if not p.is_file():
            raise CheckpointError(f"{p}: no such model file")
        return load_quality_map_model(p)
    return load_checkpoint(p)


def is_quality_map_model(model: object) -> bool:
    """Whether :func:`load_model` gave an ONNX quality-map model (not a graspbag checkpoint)."""
    return not isinstance(model, Checkpoint)


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Read a checkpoint without executing pickled code; every failure is a :class:`CheckpointError`."""
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: no such checkpoint file")
    try:
        with warnings.catch_warnings():  # the quantised tensors of an old (FX) int8 export
            for message in (r".*TypedStorage is deprecated.*", r".*quantized tensor creation functions.*"):
                warnings.filterwarnings("ignore", message=message)
            payload = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many kinds for a file that is not a checkpoint
        first = str(err).strip().splitlines()[0][:200] if str(err).strip() else type(err).__name__
        raise CheckpointError(f"{p}: not a graspbag checkpoint (torch.load says: {first})") from err
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(
            f"{p}: not a graspbag checkpoint (no '{FORMAT}' header); train one with graspbag train"
        )
    if payload.get("version") != VERSION:
        raise CheckpointError(
            f"{p}: checkpoint format version {payload.get('version')} is not supported "
            f"(this graspbag reads version {VERSION})"
        )
    try:
        config = ModelConfig(**payload["config"])
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{p}: bad model config in the checkpoint: {err}") from err
    ckpt = Checkpoint(
        config,
        payload["state_dict"],
        payload.get("provenance") or {},
        payload.get("training_state"),
        file_sha256(p),
        _int8_ir(p, payload.get("int8_openvino")),
        "int8_state_dict" in payload,
    )
    return _with_int8_beside(ckpt, p)


INT8_FORMAT = "graspbag-int8"


def int8_beside(path: Path) -> Path:
    """Where the int8 network of checkpoint ``path`` may be kept beside it (``m5.pt`` → ``m5.int8``):
    the shipped models' int8 networks live there, so that each file stays under 10 MB and the fp32
    checkpoint's bytes (and sha256) do not change."""
    return path.with_suffix(".int8")


def _with_int8_beside(ckpt: Checkpoint, path: Path) -> Checkpoint:
    """``ckpt`` with the int8 network kept beside it (:func:`int8_beside`), when it has none of its own
    and that file was made for exactly this checkpoint (its sha256); one made for another is ignored,
    and the provenance says so (``int8_beside_ignored``)."""
    side = int8_beside(path)
    if ckpt.int8_openvino is not None or not side.is_file():
        return ckpt
    try:
        payload = torch.load(side, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many kinds for a file that is not one
        raise CheckpointError(
            f"{side}: not a graspbag int8 network ({type(err).__name__}); remove it"
        ) from err
    if not isinstance(payload, dict) or payload.get("format") != INT8_FORMAT:
        raise CheckpointError(f"{side}: not a graspbag int8 network (no '{INT8_FORMAT}' header); remove it")
    if payload.get("for_sha256") != ckpt.sha256:
        why = (
            f"{side.name} was made for another checkpoint (sha256 {str(payload.get('for_sha256'))[:12]}), not this "
            f"one ({ckpt.sha256[:12]}): make it again with graspbag export {path.name} --int8 --beside --calibrate DATA"
        )
        return replace(ckpt, provenance={**ckpt.provenance, "int8_beside_ignored": why})
    record = dict(payload.get("int8") or {})
    record["file"] = side.name
    try:
        ir = {k: zlib.decompress(v.numpy().tobytes()) for k, v in payload["int8_openvino_zlib"].items()}
    except (KeyError, AttributeError, TypeError, zlib.error) as err:
        raise CheckpointError(
            f"{side}: its int8 network is damaged ({type(err).__name__}); remove it"
        ) from err
    return replace(ckpt, int8_openvino=_int8_ir(side, ir), provenance={**ckpt.provenance, "int8": record})


def _pack(data: bytes) -> torch.Tensor:
    """Bytes as a zlib-compressed uint8 tensor: what ``torch.save`` stores at its size (a pickled
    ``bytes`` grows by half: protocol 2 writes it as latin-1 text), and the IR's weights compress by a
    tenth."""
    return torch.frombuffer(bytearray(zlib.compress(data, 9)), dtype=torch.uint8)


def _int8_ir(path: Path, ir: Any) -> dict[str, bytes] | None:
    if ir is None:
        return None
    if not isinstance(ir, dict) or not all(isinstance(ir.get(k), bytes) for k in ("xml", "bin")):
        raise CheckpointError(
            f"{path}: the int8 network in the checkpoint is damaged (no OpenVINO xml and bin)"
        )
    return {"xml": ir["xml"], "bin": ir["bin"]}


def int8_agreement(
    ckpt: Checkpoint, model: Fcrn, int8_ir: dict[str, bytes], batches: list[torch.Tensor]
) -> float:
    """The share of ``batches``' images on which the int8 network's top-1 grasp is fp32's (the
    rectangle metric; both "no grasp" counts as agreeing), ranked as runs rank them."""
    from graspbag.core.metric import top1_agreement
    from graspbag.model import openvino_engine
    from graspbag.model.inference import Predictor

    ranking = ckpt.ranking(RankingConfig())
    cpu = torch.device("cpu")
    fp32 = Predictor(model, cpu, Precision.FP32, ranking)
    int8 = Predictor(
        openvino_engine.Network(openvino_engine.from_bytes(int8_ir), Precision.INT8),
        cpu,
        Precision.INT8,
        ranking,
    )
    tops: dict[str, list[Any]] = {"fp32": [], "int8": []}
    for batch in batches:
        for name, predictor in (("fp32", fp32), ("int8", int8)):
            result = predictor.rank(predictor.maps(batch))
            tops[name] += [h[0].grasp for h in result.all_hypotheses([Affine.identity()] * len(batch))]
    return top1_agreement(tops["fp32"], tops["int8"])


#: what else is measured of a fresh int8 network, into its provenance: (checkpoint, float model, int8 IR)
Measure = Callable[[Checkpoint, Fcrn, dict[str, bytes]], dict[str, Any]]


def _quantised(
    ckpt: Checkpoint,
    model: Fcrn,
    calibrate: str | Path,
    calibration_images: int,
    measure: Measure | None = None,
) -> tuple[dict[str, bytes], dict[str, Any]]:
    """The int8 network of ``model`` calibrated on up to ``calibration_images`` images of ``calibrate``,
    and its provenance (with its top-1 agreement with fp32 on those images, and ``measure``'s record)."""
    from graspbag.model import openvino_engine
    from graspbag.model.calibration import calibration_batches

    openvino_engine.require("--int8")
    batches = list(calibration_batches(calibrate, ckpt.preprocess(), calibration_images))
    quantised, images = openvino_engine.quantise(model, model.config.input_px, batches)
    int8_ir = openvino_engine.to_bytes(quantised)
    return int8_ir, {
        "calibration": Path(
            calibrate
        ).name,  # its name: a path of the machine that made it means nothing elsewhere
        "calibration_images": images,
        "flow": openvino_engine.FLOW,
        "openvino": openvino_engine.version(),
        "nncf": openvino_engine.nncf_version(),
        # what --engine auto asks before it considers int8 (>= 0.98)
        "agreement": round(int8_agreement(ckpt, model, int8_ir, batches), 4),
        "agreement_on": f"its {images} calibration images: the share whose top-1 grasp int8 and fp32 agree on",
        **(measure(ckpt, model, int8_ir) if measure is not None else {}),
    }


def export_int8_beside(
    src: str | Path, calibrate: str | Path, calibration_images: int = 64, measure: Measure | None = None
) -> Path:
    """The int8 network of checkpoint ``src`` written beside it (:func:`int8_beside`), the checkpoint
    itself untouched; loading ``src`` then finds it."""
    path = Path(src)
    ckpt = load_checkpoint(path)
    int8_ir, record = _quantised(ckpt, ckpt.build(), calibrate, calibration_images, measure)
    return _write_int8_beside(path, ckpt.sha256, int8_ir, record)


def _write_int8_beside(path: Path, sha256: str, int8_ir: dict[str, bytes], record: dict[str, Any]) -> Path:
    """The int8 network ``int8_ir`` (its provenance ``record``) written beside checkpoint ``path``, bound
    to that checkpoint's ``sha256``."""
    packed = {k: _pack(v) for k, v in int8_ir.items()}
    record = {k: v for k, v in record.items() if k != "file"}  # where it lies is read at load time
    buffer = io.BytesIO()
    torch.save(
        {"format": INT8_FORMAT, "for_sha256": sha256, "int8_openvino_zlib": packed, "int8": record}, buffer
    )
    return write_atomic(int8_beside(path), buffer.getvalue(), "int8 network")


def int8_kept_beside(ckpt: Checkpoint) -> bool:
    """Whether ``ckpt``'s int8 network was read from a file beside it (:func:`int8_beside`), not from
    the checkpoint itself."""
    return ckpt.int8_openvino is not None and "file" in ckpt.provenance.get("int8", {})


def _without_paths(provenance: dict[str, Any]) -> dict[str, Any]:
    """``provenance`` with the paths of the machine that trained it (its data, mixed data and
    initialisation) cut to their file names: elsewhere a path means nothing (the sha256 the
    initialisation note carries says which file it was)."""
    out = dict(provenance)
    for key in ("data", "mix"):
        if out.get(key):
            out[key] = Path(str(out[key])).name
    if isinstance(out.get("init"), str):
        out["init"] = re.sub(r"\S*/(?=[^/\s]+)", "", out["init"])
    return out


def export_checkpoint(
    src: str | Path,
    dst: str | Path,
    half: bool = False,
    label: str | None = None,
    measured: str | None = None,
    calibrate: str | Path | None = None,
    calibration_images: int = 64,
    tta: int | None = None,
    learned_ranking: dict[str, Any] | None = None,
    measure: Measure | None = None,
    refit_no_grasp: bool | None = None,
) -> Path:
    """A deployable copy: the weights and provenance without the training state, in fp16 with ``half``
    or where ``src`` stores them so, and with ``calibrate`` (a Cornell directory or MCAP, or a recording)
    an int8 network calibrated on up to ``calibration_images`` of its images, the calibration's
    provenance under ``int8``. An int8 network kept beside ``src`` (and no new one) is kept beside
    ``dst``, bound to the copy."""
    ckpt = load_checkpoint(src)
    model = ckpt.build()
    # weights stored in fp16 stay so: fp32 would double the file and add nothing
    half = half or any(v.dtype == torch.float16 for v in ckpt.state_dict.values())
    provenance = _without_paths(ckpt.provenance)
    provenance["exported_from_sha256"] = ckpt.sha256
    if label:
        provenance["label"] = label
    if measured:
        provenance["measured"] = measured
    inference = dict(provenance.get("inference", {"tta": 1, "pooling": "ranked together"}))
    if tta is not None:  # the inference it was measured with, which run and evaluate use by default
        inference.update(tta=tta, pooling="ranked together")
    if refit_no_grasp is not None:  # part of that inference too (what is not named stays as it was)
        inference["refit_no_grasp"] = refit_no_grasp
    if tta is not None or refit_no_grasp is not None:
        provenance["inference"] = inference
    if learned_ranking is not None:  # the learned score's regression (graspbag.core.learned)
        provenance["learned_ranking"] = LearnedRanker.from_dict(learned_ranking).as_dict()
    int8_ir = ckpt.int8_openvino
    if calibrate is not None:
        int8_ir, provenance["int8"] = _quantised(ckpt, model, calibrate, calibration_images, measure)
    elif int8_kept_beside(ckpt):  # a sibling stays a sibling: the copy keeps its size
        assert int8_ir is not None
        record = provenance.pop("int8")
        path = save_checkpoint(dst, model, provenance, training_state=None, half=half)
        _write_int8_beside(path, file_sha256(path), int8_ir, record)
        return path
    return save_checkpoint(dst, model, provenance, training_state=None, half=half, int8_openvino=int8_ir)
