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

A cap on the instruction sets (``ONEDNN_MAX_CPU_ISA``, or ``DNNL_MAX_CPU_ISA``, e.g. ``AVX2``) is honoured by
OpenVINO's CPU kernels but not by its ``OPTIMIZATION_CAPABILITIES`` (which still lists ``BF16`` under an ``AVX2``
cap, measured with OpenVINO 2026.4): so the flags above the cap are dropped, and so is OpenVINO's bf16. This is how
an AVX-512 machine measures what an AVX2-only one would run (``bench/inference.py`` reports the cap): the same
kernels, not the same core.

Standard library only at import: :func:`openvino_capabilities` imports OpenVINO when called.
"""

from __future__ import annotations

import os
import platform
from dataclasses import dataclass, field
from pathlib import Path

# The flags a precision choice depends on, in the order they are logged. avx512_vnni and avx_vnni are the int8
# dot products of AVX-512 and AVX2 (Alder Lake and later); without either, int8 runs on AVX2's slower multiply-adds.
FLAGS_OF_INTEREST = ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_bf16", "amx_int8")

# oneDNN's ISA cap names (upper case) -> the flags of interest kernels may still use under it. Caps below AVX2 leave
# none; ALL (or no cap) leaves every flag.
ISA_CAP_ENV = ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA")
_AVX2 = ("avx2", "fma")
_AVX512 = _AVX2 + ("avx_vnni", "avx512f")
_BF16 = _AVX512 + ("avx512_vnni", "avx512_bf16")
ISA_CAPS: dict[str, tuple[str, ...]] = {
    "SSE41": (), "AVX": (), "AVX2": _AVX2, "AVX2_VNNI": _AVX2 + ("avx_vnni",), "AVX2_VNNI_2": _AVX2 + ("avx_vnni",),
    "AVX512_CORE": _AVX512, "AVX512_CORE_VNNI": _AVX512 + ("avx512_vnni",), "AVX512_CORE_BF16": _BF16,
    "AVX512_CORE_FP16": _BF16, "AVX10_1_512": _BF16, "AVX512_CORE_AMX": FLAGS_OF_INTEREST,
    "AVX10_1_512_AMX": FLAGS_OF_INTEREST, "AVX512_CORE_AMX_FP16": FLAGS_OF_INTEREST,
    "AVX10_1_512_AMX_FP16": FLAGS_OF_INTEREST, "ALL": FLAGS_OF_INTEREST, "DEFAULT": FLAGS_OF_INTEREST,
}


@dataclass(frozen=True)
class CpuInfo:
    model: str
    flags: tuple[str, ...]  # those of FLAGS_OF_INTEREST the CPU has, in that order
    flags_known: bool  # False where /proc/cpuinfo could not be read: then only OpenVINO's answer says anything
    openvino: tuple[str, ...] | None = field(default=None)  # OPTIMIZATION_CAPABILITIES, None without OpenVINO
    isa_cap: str | None = None  # the ONEDNN_MAX_CPU_ISA in force (flags and openvino already capped), None: none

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
        cap = f" (capped at {self.isa_cap})" if self.isa_cap else ""
        return f"CPU {self.model}{cap}: flags {flags or 'none of ' + ' '.join(FLAGS_OF_INTEREST)}; " \
               f"OpenVINO capabilities {ov}; native precisions {', '.join(self.native_precisions())}"

    def key(self) -> str:
        """What a measurement made on this CPU depends on (part of the precision verdict's cache key)."""
        return f"{self.model}|{' '.join(self.flags)}|{' '.join(self.openvino or ())}" \
            + (f"|cap {self.isa_cap}" if self.isa_cap else "")

    def to_dict(self) -> dict:
        return {"model": self.model, "flags": list(self.flags), "flags_known": self.flags_known,
                "openvino": list(self.openvino) if self.openvino is not None else None, "isa_cap": self.isa_cap}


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


def isa_cap(environ=None) -> str | None:
    """The instruction-set cap in force (upper case), None when there is none; an unknown name is refused, naming
    the variable, because oneDNN would ignore it and the figures would not be what they claim."""
    env = os.environ if environ is None else environ
    for var in ISA_CAP_ENV:
        value = env.get(var, "").strip()
        if value:
            cap = value.upper()
            if cap not in ISA_CAPS:
                raise ValueError(f"{var}={value!r} is not a oneDNN ISA name; known: {', '.join(ISA_CAPS)}")
            return None if ISA_CAPS[cap] == FLAGS_OF_INTEREST else cap
    return None


def detect(openvino_capabilities=None, cpuinfo: str | Path = "/proc/cpuinfo", environ=None) -> CpuInfo:
    """This machine's CPU, under the instruction-set cap of ``environ`` (default ``os.environ``).
    ``openvino_capabilities``: the CPU device's ``OPTIMIZATION_CAPABILITIES`` where the caller has an OpenVINO core
    (None: not known)."""
    try:
        model, flags = parse_cpuinfo(Path(cpuinfo).read_text())
    except OSError:
        model, flags = None, None
    model = model or platform.processor() or platform.machine() or "unknown CPU"
    ov = tuple(str(c) for c in openvino_capabilities) if openvino_capabilities is not None else None
    cap = isa_cap(environ)
    if cap is not None:
        allowed = ISA_CAPS[cap]
        flags = tuple(f for f in flags if f in allowed) if flags is not None else None
        if ov is not None and "avx512_bf16" not in allowed:
            ov = tuple(c for c in ov if c != "BF16")
    return CpuInfo(model, flags or (), flags is not None, ov, cap)


def openvino_capabilities():
    """OpenVINO's ``OPTIMIZATION_CAPABILITIES`` of the CPU, or None when OpenVINO is not installed."""
    from .runtime import _import_openvino

    try:
        ov = _import_openvino()
    except ImportError:
        return None
    return tuple(ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"))
