"""What this CPU offers the kernels: vendor, model, feature flags, natively computed reduced precisions.

The one place capabilities are read (``/proc/cpuinfo``, once per process); the encoders, the exact
index and the benchmarks ask here. Nothing in this module imports torch at import time.

Example:
    >>> info = cpu_info()
    >>> isinstance(info.flags, frozenset)
    True
"""

from __future__ import annotations

import contextlib
import functools
import platform
from dataclasses import dataclass
from pathlib import Path

# the flags that decide a kernel (reported by the benchmarks' headers)
KERNEL_FLAGS = ("avx2", "f16c", "avx512f", "avx512_bf16", "avx512_fp16", "amx_tile", "amx_bf16", "amx_int8", "amx_fp16")


@dataclass(frozen=True)
class CpuInfo:
    """The CPU's vendor id (``GenuineIntel``, ``AuthenticAMD``, ``""`` where unknown), model name and flags."""

    vendor: str
    model: str
    flags: frozenset[str]

    @property
    def native_bf16(self) -> bool:
        """bf16 products in hardware (AMX-BF16 or AVX-512-BF16)."""
        return bool(self.flags & {"amx_bf16", "avx512_bf16"})

    @property
    def native_fp16(self) -> bool:
        """fp16 arithmetic in hardware (AVX512-FP16 or AMX-FP16)."""
        return bool(self.flags & {"avx512_fp16", "amx_fp16"})


def parse_cpuinfo(text: str) -> CpuInfo:
    """A ``CpuInfo`` from the text of ``/proc/cpuinfo`` (the first processor's lines)."""
    fields: dict[str, str] = {}
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        key = key.strip()
        if sep and key in ("vendor_id", "model name", "flags") and key not in fields:
            fields[key] = value.strip()
    return CpuInfo(fields.get("vendor_id", ""), fields.get("model name", "") or platform.processor() or "unknown CPU",
                   frozenset(fields.get("flags", "").split()))


@functools.lru_cache(maxsize=1)
def cpu_info() -> CpuInfo:
    """This machine's CPU (read once; empty flags where ``/proc/cpuinfo`` cannot be read)."""
    text = ""
    with contextlib.suppress(OSError):
        text = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
    return parse_cpuinfo(text)


def native_reduced_precisions(device: str = "cpu", info: CpuInfo | None = None) -> set[str]:
    """Reduced precisions ``device`` computes natively: a CUDA GPU both; a CPU ``bf16`` with AVX-512-BF16
    or AMX-BF16 and ``fp16`` with AVX512-FP16, neither elsewhere (nor on other devices)."""
    if str(device).startswith("cuda"):
        return {"bf16", "fp16"}
    if str(device) != "cpu":
        return set()
    info = info or cpu_info()
    return {name for name, native in (("bf16", info.native_bf16), ("fp16", info.native_fp16)) if native}


__all__ = ["CpuInfo", "KERNEL_FLAGS", "cpu_info", "native_reduced_precisions", "parse_cpuinfo"]
