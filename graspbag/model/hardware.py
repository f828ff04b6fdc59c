"""What the CPU is: its model name, its generation (vendor, family, model) and the vector instruction set
torch dispatches to. Speed differs between generations that share a model name ("AMD EPYC" is Zen 2 on
one machine and Zen 3 on the next, and int8 was 1.01x fp32 on one, 2.08x on the other), so every figure
names the generation too."""

from __future__ import annotations

import platform
from dataclasses import dataclass

import torch

#: (vendor, family, model) → the generation's name, for the CPUs these figures were measured on and
#: their neighbours; others are named by their numbers
GENERATIONS = {
    ("AuthenticAMD", 23, 1): "Zen",
    ("AuthenticAMD", 23, 8): "Zen+",
    ("AuthenticAMD", 23, 49): "Zen 2",
    ("AuthenticAMD", 23, 113): "Zen 2",
    ("AuthenticAMD", 25, 1): "Zen 3",
    ("AuthenticAMD", 25, 33): "Zen 3",
    ("AuthenticAMD", 25, 17): "Zen 4",
    ("AuthenticAMD", 25, 97): "Zen 4",
    ("AuthenticAMD", 26, 2): "Zen 5",
    ("AuthenticAMD", 26, 17): "Zen 5",
    ("GenuineIntel", 6, 85): "Skylake / Cascade Lake (server)",
    ("GenuineIntel", 6, 106): "Ice Lake (server)",
    ("GenuineIntel", 6, 143): "Sapphire Rapids",
    ("GenuineIntel", 6, 207): "Emerald Rapids",
    ("GenuineIntel", 6, 173): "Granite Rapids",
}


@dataclass(frozen=True, slots=True)
class CpuId:
    vendor: str  #: ``vendor_id``: AuthenticAMD, GenuineIntel, ...
    family: int
    model: int

    @property
    def generation(self) -> str:
        """A name for the generation (``Zen 3``), else ``family F model M``."""
        return GENERATIONS.get(
            (self.vendor, self.family, self.model), f"family {self.family} model {self.model}"
        )


def cpu_id(cpuinfo: str = "/proc/cpuinfo") -> CpuId | None:
    """The CPU's vendor, family and model from ``cpuinfo``; None where there is none (not Linux, or not
    x86)."""
    fields: dict[str, str] = {}
    try:
        with open(cpuinfo, encoding="ascii", errors="replace") as f:
            for line in f:
                if not line.strip():
                    break  # the first processor's block is enough
                key, _, value = line.partition(":")
                fields[key.strip()] = value.strip()
    except OSError:
        return None
    try:
        return CpuId(fields["vendor_id"], int(fields["cpu family"]), int(fields["model"]))
    except (KeyError, ValueError):
        return None


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what :mod:`platform` knows."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_capability() -> str:
    """The vector instruction set torch's kernels dispatch to here (``AVX2``, ``AVX512``, ...)."""
    try:
        return str(torch.backends.cpu.get_cpu_capability())
    except (AttributeError, RuntimeError):  # older torch
        return "unknown"
