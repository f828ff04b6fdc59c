"""The forward pass in OpenVINO (``--engine openvino``, and every int8 network): fp32, bf16 where the CPU
computes it natively, int8 quantised after training by NNCF.

The network goes to OpenVINO in the form the ONNX export uses (:func:`graspbag.model.deployform.deploy_form`:
each fast up-convolution as one convolution and a pixel shuffle), taking ``pixels``, uint8 ``(N, 3, S, S)``
with the normalisation inside, giving ``maps``, float32 ``(N, M, S/2, S/2)``; the batch is dynamic.

Nothing is converted or compiled twice: a checkpoint's float network is converted once and kept as
OpenVINO IR under the cache directory, named by the checkpoint's sha256 and the OpenVINO and graspbag
versions; an int8 network is stored *in* the checkpoint as IR (``graspbag export --int8``), so a run
never quantises; and OpenVINO keeps each compiled network (``CACHE_DIR``) so a second run loads it
instead of compiling. OpenVINO is an optional extra (``pip install 'graspbag[openvino]'``); without it
``--engine openvino`` and int8 are usage errors that say how to install it, before any model loads.
"""

from __future__ import annotations

import functools
import logging
import queue
import tempfile
import warnings
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from graspbag import __version__
from graspbag.errors import CheckpointError, ConfigError, OutputError
from graspbag.model.config import Precision, PrecisionUnavailable
from graspbag.model.hardware import cpu_model
from graspbag.model.network import Fcrn
from graspbag.model.peer import PeerNetwork, cache_root, write_entry

INSTALL = "pip install 'graspbag[openvino]' (openvino, and nncf for int8)"
#: the heads (the maps the GMM ranking fits) stay in fp32 in an int8 network: small errors there swap
#: hypotheses that score alike
KEEP_FLOAT = r".*heads.*"
BIAS_CORRECTION_SHARE = 5  #: NNCF's full bias correction uses 1/5 of ``subset_size`` items
FLOW = (
    "NNCF post-training quantisation of the OpenVINO network (the performance preset: symmetric int8; full "
    "bias correction on every calibration image; the heads and the stem (the encoder's convolutions at "
    "half the input's size) kept fp32)"
)


def installed() -> bool:
    try:
        import openvino  # noqa: F401
    except ImportError:
        return False
    return True


def require(what: str = "--engine openvino") -> None:
    """A usage error naming the install when OpenVINO is missing."""
    if not installed():
        raise ConfigError(f"{what} needs OpenVINO: {INSTALL}")


def require_nncf() -> None:
    try:
        import nncf  # noqa: F401
    except ImportError as err:
        raise ConfigError(f"--int8 needs NNCF: {INSTALL}") from err


@functools.cache
def _core() -> Any:
    import openvino as ov

    return ov.Core()


def version() -> str:
    import openvino as ov

    return str(ov.get_version()).split("-", 1)[0]


def nncf_version() -> str:
    import nncf

    return str(nncf.__version__)


@functools.cache
def capabilities() -> frozenset[str]:
    """What OpenVINO's CPU plugin computes here (``FP32``, ``BF16``, ``INT8``, ...); empty without
    OpenVINO."""
    if not installed():
        return frozenset()
    return frozenset(str(c) for c in _core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"))


def support(precision: Precision | str) -> tuple[bool, str]:
    """Whether OpenVINO runs ``precision`` on this CPU, and why (bf16 only where the CPU computes it
    natively: OpenVINO reports BF16 for AMX and AVX-512 BF16 parts)."""
    precision = Precision(precision)
    if not installed():
        return False, f"{precision.value} in OpenVINO needs OpenVINO: {INSTALL}"
    if precision is Precision.FP16:
        return False, "fp16 is for CUDA; on the CPU use bf16 (where the CPU has it), int8 or fp32"
    caps = capabilities()
    name = precision.value.upper()
    if name in caps:
        return True, f"OpenVINO {version()} on {cpu_model()} computes {precision.value}"
    return (
        False,
        f"OpenVINO {version()} on {cpu_model()} computes {', '.join(sorted(caps)) or 'nothing'}, not {name}",
    )


def check(precision: Precision | str, device: torch.device | None = None) -> Precision:
    """``precision`` when OpenVINO runs it here, else a usage error naming what there is."""
    require()
    precision = Precision(precision)
    if device is not None and device.type != "cpu":
        raise PrecisionUnavailable(f"--engine openvino runs on the CPU, not {device.type}; use --device cpu")
    ok, why = support(precision)
    if not ok:
        there = ", ".join(p.value for p in Precision if support(p)[0])
        raise PrecisionUnavailable(
            f"--precision {precision.value} is not available in OpenVINO: {why}; it has: {there}"
        )
    return precision


def cache_dir() -> Path:
    """``$GRASPBAG_CACHE_DIR/openvino`` (else ``~/.cache/graspbag/openvino``): converted networks and
    OpenVINO's compiled ones."""
    return cache_root() / "openvino"


def convert(model: Fcrn, input_px: int) -> Any:
    """An FCRN (eval mode) as an OpenVINO model ``pixels`` -> ``maps``, dynamic in the batch."""
    import openvino as ov

    from graspbag.model.deployform import MapsOnly, deploy_form

    net = MapsOnly(deploy_form(model)).eval()
    example = torch.zeros(1, 3, input_px, input_px, dtype=torch.uint8)
    # where NNCF is imported (export --int8), the converter imports nncf.torch, which imports
    # torch.utils.cpp_extension, which logs "No CUDA runtime is found" on every machine without CUDA
    cpp_extension_log = logging.getLogger("torch.utils.cpp_extension")
    level = cpp_extension_log.level
    cpp_extension_log.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # tracer warnings about the batch as a Python number
            converted = ov.convert_model(net, example_input=example, input=[(-1, 3, input_px, input_px)])
    finally:
        cpp_extension_log.setLevel(level)
    converted.inputs[0].get_tensor().set_names({"pixels"})
    converted.outputs[0].get_tensor().set_names({"maps"})
    return converted


def to_bytes(model: Any) -> dict[str, bytes]:
    """An OpenVINO model as IR bytes (``xml``, ``bin``): what a checkpoint stores. OpenVINO writes IR
    only to files: a temporary directory, removed after; a failure there (a full disk) is one
    :class:`~graspbag.errors.OutputError` naming it."""
    import openvino as ov

    with tempfile.TemporaryDirectory(prefix="graspbag-ov-") as tmp:
        xml = Path(tmp) / "model.xml"
        try:
            ov.save_model(model, xml, compress_to_fp16=False)
            return {"xml": xml.read_bytes(), "bin": xml.with_suffix(".bin").read_bytes()}
        except (RuntimeError, OSError) as err:
            detail = str(err).strip().splitlines()[0][:200] if str(err).strip() else type(err).__name__
            raise OutputError(f"{tmp}: OpenVINO could not write the network there ({detail})") from err


def from_bytes(ir: Mapping[str, bytes]) -> Any:
    import openvino as ov

    try:
        weights = ov.Tensor(np.frombuffer(ir["bin"], dtype=np.uint8).copy())
        return _core().read_model(model=ir["xml"].decode("utf-8"), weights=weights)
    except (KeyError, RuntimeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"the checkpoint's OpenVINO network does not load: {str(err)[:300]}") from err


def cached(ckpt: Any) -> Any:
    """The checkpoint's float network in OpenVINO, converted on first use and kept as IR in
    :func:`cache_dir` (a damaged cache entry is converted again)."""
    key = f"{ckpt.sha256[:24]}-ov{version()}-graspbag{__version__}"
    xml = cache_dir() / f"{key}.xml"
    if xml.exists() and xml.with_suffix(".bin").exists():
        try:
            return _core().read_model(str(xml))
        except RuntimeError:
            pass
    model = convert(ckpt.build(), ckpt.config.input_px)
    try:
        ir = to_bytes(model)
    except OutputError:
        return model  # an unwritable temporary directory costs the next run a conversion, nothing else
    write_entry(xml.with_suffix(".bin"), ir["bin"])
    write_entry(xml, ir["xml"])  # the xml last: it is what marks the entry complete
    return model


def quantise(
    model: Fcrn,
    input_px: int,
    batches: Iterable[torch.Tensor],
    keep_stem: bool = True,
    every_image: bool = True,
) -> tuple[Any, int]:
    """The int8 OpenVINO network of ``model`` calibrated on ``batches`` of ``(B, 3, S, S)`` uint8
    images (NNCF's post-training quantisation; the heads stay fp32), and how many images calibrated it.
    ``keep_stem`` and ``every_image`` are the flow's two measured choices (the stem in fp32, the bias
    correction on every image), switchable only to measure them again (``docs/int8_flow.py``)."""
    require_nncf()
    import contextlib
    import sys

    images = [b.numpy() for b in batches]
    count = sum(len(b) for b in images)
    if count == 0:
        raise ConfigError("no calibration images: int8 ranges are measured on the images you name")
    float_model = convert(model, input_px)
    import nncf

    logging.getLogger("nncf").setLevel(logging.ERROR)
    with contextlib.redirect_stdout(sys.stderr):  # NNCF's progress bars: never into a bench's JSON
        quantised = nncf.quantize(
            float_model,
            nncf.Dataset(images),
            # NNCF counts the dataset's items (our batches), and its full bias correction takes a fifth
            # of subset_size: five times the batches, so that it, like the ranges, sees every image (with
            # len(images) it saw one batch of 8)
            subset_size=(BIAS_CORRECTION_SHARE if every_image else 1) * len(images),
            # the full bias correction: top-1 agreement with fp32 on the real sample 0.98 against 0.96
            # with the fast one (the ResNet-18 cornell-sample, 50 images), at the same speed
            fast_bias_correction=False,
            ignored_scope=nncf.IgnoredScope(
                names=stem_convolutions(float_model, input_px) if keep_stem else [],
                patterns=[KEEP_FLOAT],
                validate=False,
            ),
        )
    return quantised, count


def stem_convolutions(float_model: Any, input_px: int) -> list[str]:
    """The names of the network's first convolutions, up to the first whose output is smaller than half
    the input: the stem (a ResNet's 7x7 convolution; an EfficientNet-Lite's stem and first block), kept
    fp32 in an int8 network. On cornell-sample (EfficientNet-Lite0, 256 px) the quantised stem was half
    of the int8 maps' error (max |int8 - fp32| 0.21 of the peak, 0.11 with it kept fp32), for 5-10 %
    fewer int8 frames/s (``docs/int8.md``)."""
    names = []
    for op in float_model.get_ordered_ops():
        if op.get_type_name() in ("Convolution", "GroupConvolution"):
            rows = op.get_output_partial_shape(0)[2]
            if rows.is_static and rows.get_length() < input_px // 2:
                break
            names.append(op.get_friendly_name())
    return names


class Network(PeerNetwork):
    """An OpenVINO network compiled for this CPU at one precision: ``(B, 3, S, S)`` uint8 in, float32
    maps out (torch tensors). Compiled when made (a network OpenVINO cannot compile fails at the model's
    load, not at the first frame), with OpenVINO's compiled-model cache."""

    engine = "openvino"

    def __init__(
        self, model: Any, precision: Precision | str, threads: int | None = None, streams: int = 1
    ) -> None:
        super().__init__(precision)
        self.model = model
        self.threads = threads
        #: batches it runs at once, each on its own stream and request (OpenVINO's throughput mode, the
        #: threads shared out among the streams); 1: one batch on every thread (the latency mode)
        self.in_flight = streams
        self._requests: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self.compile()

    def check(self, device: torch.device) -> None:
        check(self.precision, device)

    def compile(self) -> None:
        hint = {Precision.BF16: "bf16"}.get(self.precision, "f32")  # int8: the network's own types
        config: dict[str, Any] = {
            "INFERENCE_NUM_THREADS": self.threads or torch.get_num_threads(),
            "INFERENCE_PRECISION_HINT": hint,
            "PERFORMANCE_HINT": "LATENCY",
            "CACHE_DIR": str(cache_dir() / "compiled"),
        }
        if self.in_flight > 1:
            config.update(PERFORMANCE_HINT="THROUGHPUT", NUM_STREAMS=self.in_flight)
        try:
            compiled = _core().compile_model(self.model, "CPU", config)
            for _ in range(self.in_flight):
                self._requests.put(compiled.create_infer_request())
        except RuntimeError as err:
            raise CheckpointError(f"OpenVINO cannot compile the network: {str(err)[:300]}") from err

    def __call__(self, pixels: torch.Tensor) -> torch.Tensor:
        """The maps of one batch; safe from :attr:`in_flight` threads at once (each takes a free request)."""
        x = np.ascontiguousarray(pixels.cpu().numpy(), dtype=np.uint8)
        request = self._requests.get()
        try:
            out = request.infer({0: x})
            return torch.from_numpy(np.array(out[0], dtype=np.float32, copy=True))
        finally:
            self._requests.put(request)
