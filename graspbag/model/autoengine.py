"""``--engine auto``: the fastest engine and precision for this machine and this checkpoint.

Which engine is fastest depends on the CPU's generation as much as on its instruction set (on one AVX2
EPYC OpenVINO's int8 ran the paper's model 2.08x the fused fp32 engine, on another 1.01x), so it is
measured, not assumed: every candidate this checkpoint and this CPU support runs the real network on
a batch of the run's size (the median of a few timed passes, taken in turns, each after an untimed
pass of the same candidate: a slow spell of the machine falls on all, and each pass finds its own
caches, as in a run), and the fastest wins.
OpenVINO is timed as the run will use it: with the run's batches in flight (two on two or more
threads, each on a stream of its own: ``graspbag.run.detector.batches_in_flight``), its frames per
second over the batches that went through together; timed one batch at a time it would lose to an
engine that the run, with its streams, is slower than.
The choice is remembered under ``$GRASPBAG_CACHE_DIR/auto`` by what it depends on (the CPU's model,
generation and capability, the checkpoint's sha256, the batch size, the precision asked for,
OpenVINO's batches in flight, the versions of torch, OpenVINO, onnxruntime and graspbag), so later
runs pay nothing.

Candidates on the CPU: the fused engine at fp32, and at bf16 where the CPU computes it natively (AMX
or AVX-512 BF16); OpenVINO at every float precision it reports, and at int8 where the checkpoint
carries an int8 network whose agreement with fp32 was measured at 0.98 or more; onnxruntime at fp32.
An engine that is not installed is not a candidate. On CUDA there is nothing to measure: the fused
engine at the device's default precision (the rule).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import statistics
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from typing import Any, cast

import torch

from graspbag import __version__
from graspbag.core.ranking import RankingConfig
from graspbag.errors import GraspbagError
from graspbag.model.checkpoint import Checkpoint
from graspbag.model.config import Precision
from graspbag.model.inference import Engine, Predictor
from graspbag.model.peer import cache_root, write_entry
from graspbag.model.precision import cpu_model, default_precision, machine, native_bf16

MIN_INT8_AGREEMENT = 0.98  #: int8 is a candidate only where its top-1 agreement with fp32 reached this
TIMED = 3  #: timed passes per candidate (after one warm-up)


@dataclass(frozen=True, slots=True)
class Choice:
    """The engine and precision chosen, and why."""

    engine: str
    precision: str
    why: str
    ms_per_frame: dict[str, float] = field(default_factory=dict)  #: "engine precision" → ms per input
    skipped: dict[str, str] = field(default_factory=dict)  #: candidates left out, and why
    from_cache: bool = False

    @property
    def name(self) -> str:
        return f"{self.engine} {self.precision}"

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def candidates(
    ckpt: Checkpoint, device: torch.device, precision: Precision | None
) -> tuple[list[tuple[Engine, Precision]], dict[str, str]]:
    """The (engine, precision) pairs that can run here at ``precision`` (None: any), and those left
    out with why."""
    from graspbag.model import onnxruntime_engine, openvino_engine
    from graspbag.model.checkpoint import is_quality_map_model

    if is_quality_map_model(ckpt):  # an ONNX detector: the runtimes that read ONNX, fp32
        runtimes = {
            Engine.ONNXRUNTIME: onnxruntime_engine.installed(),
            Engine.OPENVINO: openvino_engine.installed(),
        }
        own = cast(Any, ckpt).contract.precision  # its graph's: int8 when quantised, else fp32
        return [(e, own) for e, ok in runtimes.items() if ok], {
            "fused": "an ONNX model: the torch engines run graspbag's own networks only",
            **{e.value: "not installed" for e, ok in runtimes.items() if not ok},
        }
    if device.type != "cpu":
        return [(Engine.FUSED, precision or default_precision(device))], {}
    wanted = [precision] if precision is not None else [Precision.FP32, Precision.BF16, Precision.INT8]
    out: list[tuple[Engine, Precision]] = []
    skipped: dict[str, str] = {}
    ov = openvino_engine.installed()
    for p in wanted:
        if p is Precision.FP32:
            out.append((Engine.FUSED, p))
        elif p is Precision.BF16:
            if native_bf16():
                out.append((Engine.FUSED, p))
            else:
                skipped[f"fused {p.value}"] = "this CPU has no native bf16 convolutions (AMX or AVX-512 BF16)"
        if p is Precision.INT8:
            # the agreement gate is for auto's own choice of precision; --precision int8 asked for it
            why = _int8_unusable(ckpt, gated=precision is None)
            if why is None and ov and openvino_engine.support(p)[0]:
                out.append((Engine.OPENVINO, p))
            else:
                skipped[f"openvino {p.value}"] = why or "OpenVINO is not installed or has no int8 here"
            continue
        if ov and openvino_engine.support(p)[0]:
            out.append((Engine.OPENVINO, p))
        if p is Precision.FP32 and onnxruntime_engine.installed():
            out.append((Engine.ONNXRUNTIME, p))
    return out, skipped


def _int8_unusable(ckpt: Checkpoint, gated: bool = True) -> str | None:
    """Why the checkpoint's int8 network is not a candidate (None: it is); ``gated``: only if its
    agreement with fp32 was measured at :data:`MIN_INT8_AGREEMENT` or more."""
    if ckpt.int8_openvino is None:
        return "the checkpoint carries no int8 network (graspbag export --int8)"
    if not gated:
        return None
    agreement = ckpt.provenance.get("int8", {}).get("agreement")
    if agreement is None:
        return "its int8 network's agreement with fp32 was not measured"
    if float(agreement) < MIN_INT8_AGREEMENT:
        return (
            f"its int8 network agrees with fp32 on {float(agreement):.2f} of frames (< {MIN_INT8_AGREEMENT})"
        )
    return None


def _key(
    ckpt: Checkpoint, device: torch.device, precision: Precision | None, batch: int, in_flight: int
) -> str:
    m = machine(device)
    parts = {
        "cpu": [m.get("cpu"), m.get("cpu_vendor"), m.get("cpu_family"), m.get("cpu_model_number")],
        "capability": m.get("cpu_capability"),
        "bf16": m.get("cpu_bf16_native"),
        "threads": m.get("threads"),
        "checkpoint": ckpt.sha256,
        # the int8 network may be kept beside the checkpoint: the same checkpoint bytes, another candidate
        "int8": hashlib.sha256(ckpt.int8_openvino["bin"]).hexdigest()[:16] if ckpt.int8_openvino else None,
        "batch": batch,
        "precision": precision.value if precision else "auto",
        "openvino_in_flight": in_flight,
        "torch": torch.__version__,
        "openvino": m.get("openvino"),
        "onnxruntime": _onnxruntime_version(),
        "graspbag": __version__,
        "device": str(device),
    }
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:24]


def _onnxruntime_version() -> str | None:
    from graspbag.model import onnxruntime_engine

    if not onnxruntime_engine.installed():
        return None
    import onnxruntime

    return str(onnxruntime.__version__)


def choose(
    ckpt: Checkpoint,
    device: torch.device,
    precision: Precision | None,
    batch: int,
    input_px: int,
    in_flight: int = 1,
) -> Choice:
    """The fastest candidate for ``ckpt`` on ``device`` at ``precision`` (None: any), from the cache
    or measured now on a batch of ``batch`` frames of ``input_px`` pixels, OpenVINO with ``in_flight``
    batches at once on as many streams (see the module doc)."""
    found, skipped = candidates(ckpt, device, precision)
    if not found:
        wanted = precision.value if precision else "any precision"
        raise GraspbagError(f"--engine auto: no engine runs {wanted} here: " + "; ".join(skipped.values()))
    if len(found) == 1:
        (engine, p) = found[0]
        rule = "the only candidate" if device.type == "cpu" else f"the rule on {device.type}"
        return Choice(engine.value, p.value, f"{rule} ({engine.value} {p.value})", skipped=skipped)
    path = cache_root() / "auto" / f"{_key(ckpt, device, precision, batch, in_flight)}.json"
    try:
        cached = json.loads(path.read_text())
        return Choice(**{**cached, "from_cache": True})
    except (OSError, ValueError, TypeError):
        pass  # not measured yet on this machine (or a damaged entry): measure
    pixels = _example_input(ckpt, batch, input_px)
    with contextlib.ExitStack() as stack:
        passes: dict[str, Callable[[], float]] = {}
        for engine, p in found:
            try:
                streams = in_flight if engine is Engine.OPENVINO else 1
                passes[f"{engine.value} {p.value}"] = _pass(ckpt, device, engine, p, pixels, streams, stack)
            except Exception as err:  # a runtime that cannot take this network (its own errors)
                skipped[f"{engine.value} {p.value}"] = f"{type(err).__name__}: {err}"[:300]
        measured = _in_turns(passes, skipped)
    if not measured:
        raise GraspbagError("--engine auto: no candidate ran: " + "; ".join(skipped.values()))
    best = min(measured, key=measured.__getitem__)
    engine_name, precision_name = best.split()
    others = ", ".join(f"{k} {v:.1f}" for k, v in sorted(measured.items(), key=lambda kv: kv[1]))
    streamed = in_flight > 1 and any(k.startswith(f"{Engine.OPENVINO.value} ") for k in measured)
    how = f", OpenVINO with {in_flight} batches in flight" if streamed else ""
    choice = Choice(
        engine_name,
        precision_name,
        f"the fastest here, ms per network input (a frame or one of its views) at {batch} a pass{how}: "
        f"{others} ({_where()})",
        {k: round(v, 3) for k, v in measured.items()},
        skipped,
    )
    write_entry(path, json.dumps(choice.as_dict(), indent=1).encode())
    return choice


def _example_input(ckpt: Any, batch: int, input_px: int) -> torch.Tensor:
    """A batch the network takes: uint8 RGB; for an ONNX detector that sees depth, float32 depth in
    metres (0.5 to 1 m) before RGB (:class:`graspbag.model.graspmaps.QualityMapNetwork`)."""
    rgb = torch.randint(0, 256, (batch, 3, input_px, input_px), dtype=torch.uint8)
    contract = getattr(ckpt, "contract", None)
    if contract is None or not contract.channels.needs_depth:
        return rgb
    depth = 0.5 + 0.5 * torch.rand(batch, 1, input_px, input_px)
    return torch.cat([depth, rgb.float()], dim=1)


def _where() -> str:
    from graspbag.model.hardware import cpu_id

    ident = cpu_id()
    return cpu_model() + (f", {ident.generation}" if ident else "")


def _pass(
    ckpt: Checkpoint,
    device: torch.device,
    engine: Engine,
    precision: Precision,
    pixels: torch.Tensor,
    streams: int,
    stack: contextlib.ExitStack,
) -> Callable[[], float]:
    """The network with ``engine`` at ``precision`` as one timed pass: ms per input image of its forward
    pass (the first also pays first-call allocations, OpenVINO's first inference on every stream); with
    ``streams`` > 1 (OpenVINO), that many batches at once from as many threads (their pool closed with
    ``stack``), ms per image of all."""
    network = ckpt.build_for(precision, engine.value, streams=streams)
    predictor = Predictor(network, device, precision, RankingConfig(), engine=engine)
    pool = stack.enter_context(ThreadPoolExecutor(streams)) if streams > 1 else None

    def together() -> None:  # one batch on this thread, or every stream busy with one of its own
        if pool is None:
            predictor.maps(pixels)
            return
        for f in [pool.submit(predictor.maps, pixels) for _ in range(streams)]:
            f.result()

    def timed() -> float:
        t0 = time.perf_counter()
        together()
        return (time.perf_counter() - t0) * 1e3 / (streams * len(pixels))

    return timed


def _in_turns(passes: dict[str, Callable[[], float]], failed: dict[str, str]) -> dict[str, float]:
    """The median of :data:`TIMED` passes of each candidate, timed in turns (one untimed and one timed
    pass of every candidate a turn, each turn starting one further on), so a spell in which the machine
    runs slower or faster falls on all of them alike, while each timed pass finds the caches its own
    pass left, as in a run; one that fails is left out with why (into ``failed``)."""
    times: dict[str, list[float]] = {name: [] for name in passes}
    names = list(passes)
    for turn in range(TIMED if names else 0):
        for name in names[turn % len(names) :] + names[: turn % len(names)]:
            if name in failed:
                continue
            try:
                passes[name]()  # untimed: the caches are the candidate before's
                times[name].append(passes[name]())
            except Exception as err:  # its runtime's own errors
                failed[name] = f"{type(err).__name__}: {err}"[:300]
    return {name: statistics.median(t) for name, t in times.items() if name not in failed and t}


def choose_engine(model: Any, asked: str, device: torch.device, batch: int) -> Choice:
    """The engine an ONNX detector (:class:`graspbag.model.graspmaps.QualityMapModel`) runs in: onnxruntime or OpenVINO as
    asked; for ``auto``, and for the torch engines (which run graspbag's own networks only: the default
    of ``evaluate``, or ``GRASPBAG_ENGINE``), the faster of the two installed here, measured once per
    machine and model like any ``--engine auto`` (:func:`choose`)."""
    from graspbag.model.graspmaps import ENGINES

    own = model.contract.precision
    if asked in ENGINES:
        return Choice(asked, own.value, "as asked")
    choice = choose(model, device, own, batch, model.contract.input_px)
    if asked != "auto":
        why = f"--engine {asked} runs graspbag's own networks only; for this ONNX model: {choice.why}"
        return replace(choice, why=why)
    return choice
