"""The forward pass in onnxruntime (``--engine onnxruntime``, fp32, the CPU provider): the graph
``graspbag export --onnx`` writes, made from the checkpoint on first use and kept under
``$GRASPBAG_CACHE_DIR/onnxruntime`` (named by the checkpoint's sha256 and the onnx and graspbag
versions), run with the threads torch has. The ``[onnx]`` extra; without it a usage error that says how
to install it, before any model loads."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from graspbag import __version__
from graspbag.errors import ConfigError
from graspbag.model.config import Precision, PrecisionUnavailable
from graspbag.model.peer import PeerNetwork, cache_root, write_entry

INSTALL = "pip install 'graspbag[onnx]' (onnx, onnxruntime)"


def installed() -> bool:
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def check(precision: Precision | str, device: torch.device | None = None) -> Precision:
    """fp32 on the CPU (what the CPU provider runs as exported), else a usage error."""
    if not installed():
        raise ConfigError(f"--engine onnxruntime needs onnxruntime: {INSTALL}")
    precision = Precision(precision)
    if device is not None and device.type != "cpu":
        raise PrecisionUnavailable(
            f"--engine onnxruntime runs on the CPU, not {device.type}; use --device cpu"
        )
    if precision is not Precision.FP32:
        raise PrecisionUnavailable(
            f"--precision {precision.value} is not available in onnxruntime: graspbag runs the exported fp32 "
            "graph; it has: fp32 (int8 and bf16: --engine openvino)"
        )
    return precision


def cached_graph(ckpt: Any) -> bytes:
    """The checkpoint's ONNX graph, exported on first use and kept in the cache."""
    import onnx

    from graspbag.model.deployform import onnx_bytes

    path = (
        cache_root() / "onnxruntime" / f"{ckpt.sha256[:24]}-onnx{onnx.__version__}-graspbag{__version__}.onnx"
    )
    if path.is_file():
        try:
            data = path.read_bytes()
            onnx.load_from_string(data)
            return data
        except Exception:  # a damaged entry: exported again
            pass
    data = onnx_bytes(ckpt.build(), ckpt.config.input_px)
    write_entry(path, data)
    return data


class Network(PeerNetwork):
    """An onnxruntime session of the exported graph (CPU provider)."""

    engine = "onnxruntime"

    def __init__(self, graph: bytes, threads: int | None = None) -> None:
        import onnxruntime as ort

        super().__init__(Precision.FP32)
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads or torch.get_num_threads()
        self.session = ort.InferenceSession(graph, options, providers=["CPUExecutionProvider"])

    def check(self, device: torch.device) -> None:
        check(self.precision, device)

    def __call__(self, pixels: torch.Tensor) -> torch.Tensor:
        x = np.ascontiguousarray(pixels.cpu().numpy(), dtype=np.uint8)
        return torch.from_numpy(self.session.run(["maps"], {"pixels": x})[0])
