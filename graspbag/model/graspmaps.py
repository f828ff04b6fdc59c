"""Other people's grasp detectors: ONNX networks with the GG-CNN / GR-ConvNet output convention.

A model of this family is an ``.onnx`` file with one input ``(N, C, S, S)`` and four outputs, the
grasp quality, ``cos 2θ``, ``sin 2θ`` and the opening, each ``(N, 1, S', S')`` (decoded by
:mod:`graspbag.core.qualitymaps`). What graspbag must know to run it is its **contract**
(:class:`Contract`), read from the file:

- the outputs: **recognised** from their names (``pos`` or ``quality``, ``cos``, ``sin``, ``width``, as
  both projects name them, with any ``_output``/``_out``/``_img`` suffix), or **declared** in the file's
  metadata (``graspbag.outputs``: ``ggcnn``, the four in that order; or ``quality=NAME,cos=NAME,...``);
- the input: its channels from the input's shape (1 depth, 3 RGB, 4 RGB-D with depth first, as
  GR-ConvNet stacks them) or ``graspbag.input``; its size from the shape or ``graspbag.input_px``;
- the crop (``graspbag.crop_px``, pixels of a 480-row image; default the input size: both projects
  crop their input from the image without resizing), the normalisation (``graspbag.normalise``:
  ``ggcnn``, theirs, the default; or ``none``) and the decoding's constants (``graspbag.threshold``,
  ``graspbag.min_distance_px``, ``graspbag.width_scale_px``).

``graspbag declare MODEL.onnx -o OUT.onnx --outputs ggcnn ...`` writes those metadata into a copy, so
the declaration travels with the model to every command and fleet worker. A file that does not fit is
refused with what was found and what is supported.

The normalisation ``ggcnn`` is the projects' (``Image.normalise``/``DepthImage.normalise``): RGB
``x / 255 - mean`` (one mean over the crop's three channels), depth (metres, holes inpainted)
``clip(d - mean, -1, 1)``; ``none`` feeds RGB 0..255 and depth in metres as they are.

Runs in onnxruntime or OpenVINO (both read ONNX), fp32; the torch engines do not apply.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from graspbag.core.qualitymaps import ROLES, PeakDecode, decode_quality_maps
from graspbag.core.ranking import RankingConfig, RankingResult, Score
from graspbag.core.transforms import Affine
from graspbag.datasets.preprocess import PreprocessConfig
from graspbag.errors import CheckpointError, ConfigError
from graspbag.model.config import Precision, PrecisionUnavailable
from graspbag.model.inference import View, map_back
from graspbag.model.peer import PeerNetwork

PREFIX = "graspbag."  #: the metadata keys graspbag reads and ``graspbag declare`` writes
ENGINES = ("onnxruntime", "openvino")
#: the names each role is recognised by (after the suffixes are taken off, lower case)
NAMES = {"quality": ("pos", "quality", "q", "qual", "point"), "cos": ("cos",), "sin": ("sin",),
         "width": ("width", "w")}  # fmt: skip
_SUFFIX = re.compile(r"(_?(output|out|img|map|pred))+$")


class Channels(StrEnum):
    """What the network sees: depth (metres), RGB, or depth then RGB (GR-ConvNet's RGB-D order)."""

    DEPTH = "depth"
    RGB = "rgb"
    RGBD = "rgbd"

    @property
    def planes(self) -> int:
        return {Channels.DEPTH: 1, Channels.RGB: 3, Channels.RGBD: 4}[self]

    @property
    def needs_depth(self) -> bool:
        return self is not Channels.RGB


class Normalise(StrEnum):
    GGCNN = "ggcnn"  #: the projects' own: RGB x/255 - mean, depth clip(d - mean, -1, 1)
    NONE = "none"  #: RGB 0..255 and depth in metres as they are


@dataclass(frozen=True, slots=True)
class Contract:
    """How to run one quality-map ONNX: names, sizes, normalisation, decoding (see the module)."""

    input_name: str
    outputs: tuple[str, str, str, str]  #: the ONNX output names of quality, cos, sin, width
    channels: Channels
    input_px: int
    map_px: int  #: the outputs' side (the input's, for both projects)
    crop_px: int  #: pixels of a 480-row image
    normalise: Normalise = Normalise.GGCNN
    decode: PeakDecode = field(default_factory=PeakDecode)
    how: str = ""  #: recognised or declared, in words
    #: the graph is quantised already (QuantizeLinear/DequantizeLinear or QLinear* nodes: an int8 ONNX
    #: its authors calibrated, e.g. with onnxruntime's quantiser); the runtimes run it as it is
    quantised: bool = False

    @property
    def precision(self) -> Precision:
        return Precision.INT8 if self.quantised else Precision.FP32

    def as_dict(self) -> dict[str, Any]:
        record = asdict(self)
        record["outputs"] = dict(zip(ROLES, self.outputs, strict=True))
        record["channels"], record["normalise"] = self.channels.value, self.normalise.value
        return record


def network_input(packed: NDArray[Any], channels: Channels, normalise: Normalise) -> NDArray[np.float32]:
    """The network's ``(B, C, S, S)`` float32 input from the reader's packing: ``(B, 3, S, S)`` RGB
    0..255, or for a model that sees depth ``(B, 4, S, S)`` depth in metres (holes filled) then RGB;
    per image as the projects normalise (``ggcnn``), or as they are (``none``)."""
    parts = []
    if channels.needs_depth:
        if packed.shape[1] != 4:
            raise ConfigError(f"this model sees {channels.value}: it needs a depth image before the RGB")
        d = packed[:, :1].astype(np.float32)
        if normalise is Normalise.GGCNN:
            d = np.clip(d - d.mean(axis=(1, 2, 3), keepdims=True), -1.0, 1.0)
        parts.append(d)
    if channels is not Channels.DEPTH:
        x = packed[:, -3:].astype(np.float32)
        if normalise is Normalise.GGCNN:
            x /= np.float32(255.0)
            x -= x.mean(axis=(1, 2, 3), keepdims=True)
        parts.append(x)
    return np.ascontiguousarray(np.concatenate(parts, axis=1), dtype=np.float32)


def _role(name: str) -> str | None:
    stem = _SUFFIX.sub("", name.lower().strip()) or name.lower()
    for role, names in NAMES.items():
        if stem in names:
            return role
    return None


def _dims(value_info: Any) -> list[int | str]:
    return [
        d.dim_value if d.HasField("dim_value") else (d.dim_param or "?")
        for d in value_info.type.tensor_type.shape.dim
    ]


def _outputs(names: list[str], declared: str | None, where: str) -> tuple[tuple[str, str, str, str], str]:
    """The output names of quality, cos, sin, width, and how they were found."""
    if declared:
        if declared == "ggcnn":
            if len(names) != 4:
                raise CheckpointError(
                    f"{where}: graspbag.outputs=ggcnn needs four outputs, the file has {names}"
                )
            return (
                names[0],
                names[1],
                names[2],
                names[3],
            ), "declared: graspbag.outputs=ggcnn (the four in order)"
        pairs = dict(p.split("=", 1) for p in declared.split(",") if "=" in p)
        if set(pairs) != set(ROLES) or any(v not in names for v in pairs.values()):
            raise CheckpointError(
                f"{where}: graspbag.outputs={declared!r}: give ggcnn or quality=NAME,cos=NAME,sin=NAME,"
                f"width=NAME with the file's output names {names}"
            )
        return (
            pairs["quality"],
            pairs["cos"],
            pairs["sin"],
            pairs["width"],
        ), f"declared: graspbag.outputs={declared}"
    found: dict[str, list[str]] = {}
    for n in names:
        role = _role(n)
        if role is not None:
            found.setdefault(role, []).append(n)
    if len(names) == 4 and all(len(found.get(r, [])) == 1 for r in ROLES):
        return tuple(found[r][0] for r in ROLES), "recognised from the output names"  # type: ignore[return-value]
    raise CheckpointError(
        f"{where}: its outputs {names} are not the GG-CNN / GR-ConvNet convention graspbag recognises (four "
        "outputs named pos or quality, cos, sin, width); if they are, in that order, declare it: "
        "graspbag declare MODEL.onnx -o OUT.onnx --outputs ggcnn"
    )


def _int(meta: dict[str, str], key: str, where: str) -> int | None:
    if key not in meta:
        return None
    try:
        value = int(meta[key])
    except ValueError as err:
        raise CheckpointError(f"{where}: metadata {PREFIX}{key}={meta[key]!r} is not an integer") from err
    if value < 16:
        raise CheckpointError(f"{where}: metadata {PREFIX}{key}={value} is too small (16 px at least)")
    return value


def _decode_config(meta: dict[str, str], where: str) -> PeakDecode:
    kinds = {"threshold": float, "min_distance_px": int, "width_scale_px": float,
             "quality_sigma_px": float, "angle_sigma_px": float, "width_sigma_px": float}  # fmt: skip
    values: dict[str, Any] = {}
    for key, kind in kinds.items():
        if key in meta:
            try:
                values[key] = kind(meta[key])
            except ValueError as err:
                raise CheckpointError(
                    f"{where}: metadata {PREFIX}{key}={meta[key]!r} is not a number"
                ) from err
    try:
        return PeakDecode(**values)
    except ConfigError as err:
        raise CheckpointError(f"{where}: {err}") from err


def read_contract(model: Any, where: str) -> Contract:
    """The contract of a loaded ``onnx.ModelProto`` (``where``: its file, for messages)."""
    meta = {p.key[len(PREFIX) :]: p.value for p in model.metadata_props if p.key.startswith(PREFIX)}
    graph = model.graph
    initialisers = {i.name for i in graph.initializer}
    inputs = [i for i in graph.input if i.name not in initialisers]
    if len(inputs) != 1:
        raise CheckpointError(
            f"{where}: a quality-map model has one input (the image), this one has {[i.name for i in inputs]}"
        )
    shape = _dims(inputs[0])
    if len(shape) != 4:
        raise CheckpointError(
            f"{where}: its input {inputs[0].name!r} is shaped {shape}; supported: (N, C, S, S)"
        )
    outputs, how = _outputs([o.name for o in graph.output], meta.get("outputs"), where)
    channels = _channels(shape[1], meta.get("input"), where)
    input_px = _int(meta, "input_px", where) or (shape[2] if isinstance(shape[2], int) and shape[2] else None)
    if input_px is None or (isinstance(shape[3], int) and shape[3] and shape[3] != shape[2]):
        raise CheckpointError(
            f"{where}: its input is shaped {shape}: graspbag needs a square input of known size; declare it: "
            "graspbag declare MODEL.onnx -o OUT.onnx --input-px S"
        )
    out_shape = _dims(next(o for o in graph.output if o.name == outputs[0]))
    side = out_shape[-1] if out_shape and isinstance(out_shape[-1], int) and out_shape[-1] else input_px
    if input_px % side:
        raise CheckpointError(
            f"{where}: its maps are {side} px for a {input_px} px input; supported: a divisor of it"
        )
    try:
        normalise = Normalise(meta.get("normalise", Normalise.GGCNN.value))
    except ValueError as err:
        raise CheckpointError(
            f"{where}: metadata {PREFIX}normalise={meta['normalise']!r}; supported: ggcnn, none"
        ) from err
    crop = _int(meta, "crop_px", where) or input_px
    quantised = any(n.op_type in _QUANTISED_OPS or n.op_type.startswith("QLinear") for n in graph.node)
    return Contract(
        inputs[0].name,
        outputs,
        channels,
        input_px,
        side,
        crop,
        normalise,
        _decode_config(meta, where),
        how,
        quantised,
    )


_QUANTISED_OPS = frozenset(
    {"QuantizeLinear", "DequantizeLinear", "DynamicQuantizeLinear", "MatMulInteger", "ConvInteger"}
)


def _channels(dim: int | str, declared: str | None, where: str) -> Channels:
    if declared is not None:
        try:
            channels = Channels(declared)
        except ValueError as err:
            raise CheckpointError(
                f"{where}: metadata {PREFIX}input={declared!r}; supported: depth, rgb, rgbd"
            ) from err
        if isinstance(dim, int) and dim and dim != channels.planes:
            raise CheckpointError(
                f"{where}: declared {declared} ({channels.planes} channels) but its input has {dim}"
            )
        return channels
    by_count = {c.planes: c for c in Channels}
    if isinstance(dim, int) and dim in by_count:
        return by_count[dim]
    raise CheckpointError(
        f"{where}: its input has {dim} channels; supported: 1 (depth), 3 (RGB), 4 (depth then RGB), or declare "
        "it: graspbag declare MODEL.onnx -o OUT.onnx --input depth|rgb|rgbd"
    )


def load_onnx(path: Path) -> Any:
    """The ``onnx.ModelProto`` of ``path``, or a CheckpointError that names the file."""
    try:
        import onnx
    except ImportError as err:
        raise ConfigError("an ONNX model needs the onnx package: pip install 'graspbag[onnx]'") from err
    try:
        return onnx.load(str(path))
    except Exception as err:  # a file that is not an ONNX protobuf
        raise CheckpointError(
            f"{path}: not a readable ONNX model: {type(err).__name__}: {str(err)[:200]}"
        ) from err


@dataclass(frozen=True)
class QualityMapConfig:
    """The sizes a quality-map model runs at (what commands read of a model's ``config``)."""

    input_px: int
    map_px: int
    hypotheses: int

    def as_dict(self) -> dict[str, Any]:
        return {"family": "quality-maps", **asdict(self)}


@dataclass(frozen=True)
class TrainedWithOnnx:
    #: the single pass, unless ``--tta`` asks for the views' maps averaged (:func:`pool_quality_views`)
    tta: int = 1


def doubled_angle_map(into: Affine) -> NDArray[np.float64]:
    """The 2x2 matrix that takes a ``(cos 2θ, sin 2θ)`` pair predicted in a transformed map to the
    reference map (``into``: reference map → transformed map, a similarity), in the projects' angle
    convention (θ counter-clockwise, y up). A direction ``u`` of the transformed map is ``L⁻¹ u`` in the
    reference (``L`` the linear part, normalised); ``2θ`` maps linearly, so the matrix's columns are the
    images of ``2θ = 0`` and ``2θ = 90°``. The test-time transforms are the square's symmetries, whose
    matrices have entries 0 and ±1: the pairs' signs flip or swap, exactly."""
    linear = np.asarray(into.matrix, dtype=np.float64)[:, :2]
    inverse = np.linalg.inv(linear / np.sqrt(abs(np.linalg.det(linear))))
    flip = np.diag([1.0, -1.0])  # theirs (y up) ↔ graspbag's (y down): θ = -φ

    def doubled(direction: NDArray[np.float64]) -> NDArray[np.float64]:
        x, y = inverse @ direction
        return np.array([x * x - y * y, 2 * x * y])

    # φ = 0 and φ = 45° (graspbag's angle) are 2φ = 0 and 90°; in theirs 2θ = 0 and -90°
    ours = np.column_stack([doubled(np.array([1.0, 0.0])), doubled(np.array([1.0, 1.0]) / np.sqrt(2))])
    out: NDArray[np.float64] = flip @ ours @ flip
    return out


def pool_quality_views(maps: NDArray[np.float32], views: list[View], side: int) -> NDArray[np.float32]:
    """``(N, 4, S, S)`` outputs of one image's test-time views → ``(4, S, S)`` in the plain crop's map
    frame: each view's maps mapped back (pixels moved, :func:`graspbag.model.inference.map_back`), its
    ``cos 2θ``/``sin 2θ`` pair turned into the plain crop's angles (:func:`doubled_angle_map`), and the
    four maps averaged over the views (quality, angle vector and opening: GR-ConvNet's ensemble of maps;
    the opening is a length, which the symmetries keep). Non-finite values count as 0, as the decode
    takes them."""
    clean = np.nan_to_num(np.asarray(maps, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    if len(views) == 1:
        only: NDArray[np.float32] = clean[0]
        return only
    plain = views[0].to_map
    total = clean[0].astype(np.float64)
    for m, view in zip(clean[1:], views[1:], strict=True):
        back = map_back(m, plain, view.to_map, side).astype(np.float64)
        d = doubled_angle_map(plain.inverse().then(view.to_map))
        cos, sin = back[1].copy(), back[2].copy()
        back[1], back[2] = d[0, 0] * cos + d[0, 1] * sin, d[1, 0] * cos + d[1, 1] * sin
        total += back
    pooled: NDArray[np.float32] = (total / len(views)).astype(np.float32)
    return pooled


@dataclass(frozen=True)
class QualityMapModel:
    """A quality-map ONNX made ready to run: what commands use of a checkpoint, for this family."""

    path: Path
    contract: Contract
    data: bytes = field(repr=False)
    sha256: str = ""
    provenance: dict[str, Any] = field(default_factory=dict)
    int8_openvino: None = None
    trained_with: TrainedWithOnnx = field(default_factory=TrainedWithOnnx)

    @property
    def config(self) -> QualityMapConfig:
        c = self.contract
        return QualityMapConfig(c.input_px, c.map_px, c.decode.peaks)

    def with_peaks(self, peaks: int | None) -> QualityMapModel:
        """The model decoding ``peaks`` hypotheses per frame (``--hypotheses``; None: as it is)."""
        if peaks is None:
            return self
        c = self.contract
        return replace(self, contract=replace(c, decode=replace(c.decode, peaks=peaks)))

    def preprocess(self) -> PreprocessConfig:
        c = self.contract
        return PreprocessConfig(crop_px=c.crop_px, input_px=c.input_px, map_px=c.map_px)

    def ranking(self, base: RankingConfig, max_opening_px: float | None = None) -> RankingConfig:
        """Hypotheses rank by their quality (the peak score); the map scores of graspbag's own models
        do not exist for these maps."""
        if base.score not in (Score.TEMPLATE, Score.PEAK):
            raise ConfigError(
                f"--score {base.score.value}: a quality-map model ranks its peaks by their quality "
                "(--score peak, what the default means for it)"
            )
        return replace(base, score=Score.PEAK)

    def build_for(
        self, precision: Precision | str, engine: str = "onnxruntime", streams: int = 1
    ) -> QualityMapNetwork:
        """The network in ``engine``; ``streams`` as :meth:`graspbag.model.checkpoint.Checkpoint.build_for`
        takes it, but an ONNX detector runs one batch at a time (``batches_in_flight`` gives it 1)."""
        if streams != 1:
            raise ConfigError(
                f"{self.path.name} is an ONNX model: it runs one batch at a time, not {streams}"
            )
        if engine not in ENGINES:
            raise ConfigError(
                f"--engine {engine}: {self.path.name} is an ONNX model; it runs in onnxruntime or openvino "
                "(or auto)"
            )
        self.check_precision(Precision(precision))
        return QualityMapNetwork(self.data, self.contract, engine)

    def check_precision(self, asked: Precision | None) -> Precision:
        """The precision it runs at: its graph's own (int8 when it is quantised, else fp32); another one
        asked for is a usage error that says so."""
        own = self.contract.precision
        if asked not in (None, own):
            how = (
                "it is a quantised (int8) graph"
                if own is Precision.INT8
                else "graspbag does not quantise ONNX models: quantise it with its own tools (onnxruntime's "
                "quantize_static makes an int8 ONNX that graspbag runs as it is)"
            )
            raise PrecisionUnavailable(
                f"--precision {asked.value}: {self.path.name} runs at {own.value}: {how}"
            )
        return own


def declare_onnx(src: Path, out: Path, values: dict[str, str]) -> Contract:
    """A copy of ``src`` with ``values`` as its ``graspbag.*`` metadata (replacing those keys), written
    only when graspbag can then read its contract (returned); :mod:`graspbag.cli` names the keys."""
    from graspbag.io.files import write_atomic

    model = load_onnx(src)
    kept = [(p.key, p.value) for p in model.metadata_props if p.key[len(PREFIX) :] not in values]
    del model.metadata_props[:]
    for key, value in [*kept, *((PREFIX + k, v) for k, v in values.items())]:
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    contract = read_contract(model, f"{src} as declared")
    write_atomic(out, model.SerializeToString(), "model")
    return contract


def load_quality_map_model(path: Path) -> QualityMapModel:
    model = load_onnx(path)
    contract = read_contract(model, str(path))
    data = path.read_bytes()
    meta = {p.key[len(PREFIX) :]: p.value for p in model.metadata_props if p.key.startswith(PREFIX)}
    provenance: dict[str, Any] = {"family": "quality-maps", "label": meta.get("label") or path.stem}
    for key in ("split", "holdout", "fold", "data"):
        if key in meta:
            provenance[key] = int(meta[key]) if key in ("holdout", "fold") else meta[key]
    return QualityMapModel(path, contract, data, hashlib.sha256(data).hexdigest(), provenance)


class QualityMapNetwork(PeerNetwork):
    """The ONNX in onnxruntime or OpenVINO (CPU, fp32): the network input (``(B, 3, S, S)`` uint8 RGB, or
    ``(B, 4, S, S)`` float32 depth in metres then RGB 0..255 for models that see depth) normalised as the
    contract says, the four outputs stacked ``(B, 4, S', S')``; :meth:`decode` gives the hypotheses."""

    def __init__(self, data: bytes, contract: Contract, engine: str, threads: int | None = None) -> None:
        super().__init__(contract.precision)
        self.engine, self.contract = engine, contract
        n = threads or torch.get_num_threads()
        self._run: Callable[[NDArray[np.float32]], list[Any]]
        if engine == "onnxruntime":
            from graspbag.model import onnxruntime_engine

            onnxruntime_engine.check(Precision.FP32)
            import onnxruntime as ort

            options = ort.SessionOptions()
            options.intra_op_num_threads = n
            session = ort.InferenceSession(data, options, providers=["CPUExecutionProvider"])
            names = list(contract.outputs)
            self._run = lambda x: session.run(names, {contract.input_name: x})
        else:
            from graspbag.model import openvino_engine

            openvino_engine.check(Precision.FP32)
            core = openvino_engine._core()
            compiled = core.compile_model(
                core.read_model(model=data, weights=b""),
                "CPU",
                {
                    "INFERENCE_NUM_THREADS": n,
                    "INFERENCE_PRECISION_HINT": "f32",
                    "PERFORMANCE_HINT": "LATENCY",
                },
            )
            request = compiled.create_infer_request()
            ports = [compiled.output(name) for name in contract.outputs]
            self._run = lambda x: [request.infer({0: x})[p] for p in ports]

    def check(self, device: torch.device) -> None:
        if device.type != "cpu":
            raise PrecisionUnavailable(f"an ONNX model runs on the CPU, not {device.type}; use --device cpu")

    def __call__(self, pixels: torch.Tensor) -> torch.Tensor:
        c = self.contract
        x = network_input(pixels.cpu().numpy(), c.channels, c.normalise)
        outs = self._run(x)
        side = self.contract.map_px
        maps = [np.asarray(o, dtype=np.float32).reshape(len(x), side, side) for o in outs]
        return torch.from_numpy(np.ascontiguousarray(np.stack(maps, axis=1)))

    def decode(self, maps: Any) -> RankingResult:
        return decode_quality_maps(maps, self.contract.decode)

    def pool(self, maps: NDArray[np.float32], views: list[View], side: int) -> NDArray[np.float32]:
        """One image's views' outputs averaged into the plain crop's four maps (:func:`pool_quality_views`)."""
        return pool_quality_views(maps, views, side)
