"""Which arithmetic the trainer uses on this machine: bf16 autocast only where the hardware has it.

bfloat16 autocast speeds training up where the CPU multiplies bf16 natively (AVX-512 BF16, AMX) or on
CUDA; elsewhere the bf16 kernels are emulated and slower than fp32 (`python -m bench training` shows
both on this CPU), so the CPU trains in fp32 there. Must never change results on a machine that
has no bf16 hardware.
"""

from __future__ import annotations

from pathlib import Path

BF16_CPU_FLAGS = ("avx512_bf16", "amx_bf16")


def cpu_bf16_flags(cpuinfo: str | None = None) -> list[str]:
    """The bf16 instruction-set flags this CPU reports (Linux /proc/cpuinfo; none elsewhere)."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return []
    flags = set()
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            flags.update(line.split(":", 1)[1].split())
    return [f for f in BF16_CPU_FLAGS if f in flags]


def use_bf16(device_type: str, requested: bool) -> bool:
    """Autocast to bfloat16 for this device? (`amp` option: on where the hardware is fast at it.)"""
    if not requested:
        return False
    return device_type == "cuda" or (device_type == "cpu" and bool(cpu_bf16_flags()))
