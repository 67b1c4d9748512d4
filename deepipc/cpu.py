"""What this CPU can run natively: its model name, the instruction sets inference cares about, OpenVINO's view.

The one place the project reads the CPU's capabilities (the inference node logs them at start, the automatic
precision choice of :mod:`deepipc.precision` and the OpenVINO backend's refusal of a precision act on them,
``bench/inference.py`` writes them into its JSON). Two sources, both cheap:

* ``/proc/cpuinfo`` (Linux): the model name and the flags of :data:`FLAGS_OF_INTEREST`, the ones that decide
  which kernels OpenVINO can use (AVX2 and AVX-512 for fp32, AVX-512 BF16 and AMX-BF16 for bf16, the VNNI and
  AMX-INT8 dot products for int8). Elsewhere the model name comes from :mod:`platform` and the flags are unknown.
* OpenVINO's ``OPTIMIZATION_CAPABILITIES`` of the CPU device, when OpenVINO is installed: what its CPU plugin
  itself decided it supports (``BF16`` only with AVX-512 BF16 or AMX; ``INT8`` on any CPU with AVX2 or better,
  through ``vpmaddubsw`` where there is no VNNI). Where both are known OpenVINO's answer decides, because it is
  what runs the model: a virtual machine may show a flag its host does not honour, never the other way round.

Standard library only at import: :func:`openvino_capabilities` imports OpenVINO when called.
"""

from __future__ import annotations

import platform
from dataclasses import dataclass, field
from pathlib import Path

# The flags a precision choice depends on, in the order they are logged. avx512_vnni and avx_vnni are the int8
# dot products of AVX-512 and AVX2 (Alder Lake and later); without either, int8 runs on AVX2's slower multiply-adds.
FLAGS_OF_INTEREST = ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_bf16", "amx_int8")


@dataclass(frozen=True)
class CpuInfo:
    model: str
    flags: tuple[str, ...]  # those of FLAGS_OF_INTEREST the CPU has, in that order
    flags_known: bool  # False where /proc/cpuinfo could not be read: then only OpenVINO's answer says anything
    openvino: tuple[str, ...] | None = field(default=None)  # OPTIMIZATION_CAPABILITIES, None without OpenVINO

    def has(self, flag: str) -> bool:
        if flag not in FLAGS_OF_INTEREST:
            raise ValueError(f"unknown CPU flag {flag!r}; known: {', '.join(FLAGS_OF_INTEREST)}")
        return flag in self.flags

    @property
    def native_bf16(self) -> bool:
        """bf16 convolutions in hardware (AVX-512 BF16 or AMX-BF16). OpenVINO's answer decides when it is known."""
        if self.openvino is not None:
            return "BF16" in self.openvino
        return self.has("avx512_bf16") or self.has("amx_bf16")

    @property
    def native_int8(self) -> bool:
        """int8 kernels OpenVINO runs on this CPU (AVX2's multiply-adds at least; VNNI and AMX-INT8 are faster)."""
        if self.openvino is not None:
            return "INT8" in self.openvino
        return self.has("avx2")

    def native_precisions(self) -> tuple[str, ...]:
        """The OpenVINO precisions this CPU runs natively, fp32 first (it always can)."""
        return ("fp32",) + (("bf16",) if self.native_bf16 else ()) + (("int8",) if self.native_int8 else ())

    def describe(self) -> str:
        """One log line: model, flags, OpenVINO's capabilities."""
        flags = " ".join(self.flags) if self.flags_known else "unknown (no /proc/cpuinfo)"
        ov = " ".join(self.openvino) if self.openvino is not None else "not installed"
        return f"CPU {self.model}: flags {flags or 'none of ' + ' '.join(FLAGS_OF_INTEREST)}; " \
               f"OpenVINO capabilities {ov}; native precisions {', '.join(self.native_precisions())}"

    def key(self) -> str:
        """What a measurement made on this CPU depends on (part of the precision verdict's cache key)."""
        return f"{self.model}|{' '.join(self.flags)}|{' '.join(self.openvino or ())}"

    def to_dict(self) -> dict:
        return {"model": self.model, "flags": list(self.flags), "flags_known": self.flags_known,
                "openvino": list(self.openvino) if self.openvino is not None else None}


def parse_cpuinfo(text: str) -> tuple[str | None, tuple[str, ...] | None]:
    """The first processor's model name and flags of interest from ``/proc/cpuinfo`` text (None when absent)."""
    model, flags = None, None
    for line in text.splitlines():
        name, sep, value = line.partition(":")
        if not sep:
            continue
        name = name.strip().lower()
        if name == "model name" and model is None:
            model = value.strip() or None
        elif name == "flags" and flags is None:
            present = set(value.split())
            flags = tuple(f for f in FLAGS_OF_INTEREST if f in present)
        if model is not None and flags is not None:
            break
    return model, flags


def detect(openvino_capabilities=None, cpuinfo: str | Path = "/proc/cpuinfo") -> CpuInfo:
    """This machine's CPU. ``openvino_capabilities``: the CPU device's ``OPTIMIZATION_CAPABILITIES`` where the
    caller has an OpenVINO core (None: not known)."""
    try:
        model, flags = parse_cpuinfo(Path(cpuinfo).read_text())
    except OSError:
        model, flags = None, None
    model = model or platform.processor() or platform.machine() or "unknown CPU"
    ov = tuple(str(c) for c in openvino_capabilities) if openvino_capabilities is not None else None
    return CpuInfo(model, flags or (), flags is not None, ov)


def openvino_capabilities():
    """OpenVINO's ``OPTIMIZATION_CAPABILITIES`` of the CPU, or None when OpenVINO is not installed."""
    from .runtime import _import_openvino

    try:
        ov = _import_openvino()
    except ImportError:
        return None
    return tuple(ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"))
