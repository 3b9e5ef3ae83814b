"""Which precision a device runs fast: ``amp="auto"`` resolves here, and the CPU is named in results.

A CPU without bf16 instructions (AVX2 only) still runs bf16 matmuls, emulated ~40x slower than fp32
(measured on a 2-core AMD EPYC: 0.7 against 34 GFLOP/s per core), so the CPU's flags alone are not
trusted: a short timed matmul of both dtypes decides.
"""

from __future__ import annotations

import functools
import logging
import pathlib
import platform
import time
import warnings

import torch

logger = logging.getLogger(__name__)

BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")
# Measured on an AVX2-only AMD EPYC (benchmarks/results/throughput.md): bf16 matmuls ~40x slower than fp32.
EMULATED_BF16_SLOWDOWN = 40
# bf16 counts as native when its matmul is at most this much slower than fp32's: AMX runs it ~4-6x
# faster, AVX512-BF16 ~2x, emulation ~40x slower. The threshold sits far from both, because a 256²
# product takes only ~50 us here and a busy machine can stretch one timing several-fold (a 1.5x
# threshold once picked fp32 on the AMX machine).
NATIVE_BF16_MAX_RATIO = 8.0
PROBE_TRIES = 3
AMP_CHOICES = ("none", "bf16", "fp16", "auto")
CPUINFO = "/proc/cpuinfo"


def _cpuinfo(field: str) -> str | None:
    """The first ``field : value`` of /proc/cpuinfo, or ``None`` where it is not readable (not Linux)."""
    try:
        for line in pathlib.Path(CPUINFO).read_text().splitlines():
            key, sep, value = line.partition(":")
            if sep and key.strip() == field:
                return value.strip()
    except OSError:
        return None
    return None


def cpu_model() -> str:
    """The CPU's model name with its x86 family, model and stepping, or the platform's word for it.

    A virtual machine's name is often only the vendor's line (``"AMD EPYC"`` for Zen 1 to Zen 4), so the
    numbers say which core a timing ran on: ``"AMD EPYC (family 25 model 1 stepping 1)"`` is a Zen 3.
    """
    name = _cpuinfo("model name") or platform.processor() or platform.machine() or "unknown CPU"
    numbers = [
        (label, _cpuinfo(field))
        for label, field in (("family", "cpu family"), ("model", "model"), ("stepping", "stepping"))
    ]
    if all(value for _, value in numbers):
        name += " (" + " ".join(f"{label} {value}" for label, value in numbers) + ")"
    return name


def cpu_bf16_flags() -> list[str] | None:
    """The CPU's bf16 instruction flags (``amx_bf16``, ``avx512_bf16``), or ``None`` where unknown (not Linux)."""
    flags = _cpuinfo("flags")
    if flags is None:
        return None
    return [flag for flag in BF16_CPU_FLAGS if flag in flags.split()]


def _matmul_seconds(dtype: torch.dtype, size: int, repeats: int) -> float:
    # A private stream: the probe runs lazily (at a model's first autocast), and drawing from the global
    # RNG there shifted every later draw of a seeded run by whether the cached probe had run before.
    generator = torch.Generator().manual_seed(0)
    a = torch.randn(size, size, generator=generator).to(dtype)
    b = torch.randn(size, size, generator=generator).to(dtype)
    torch.mm(a, b)  # warm-up (kernel selection, oneDNN's first-call set-up)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - start)
    return best


def bf16_to_fp32_time_ratio(size: int = 256, repeats: int = 5) -> float:
    """Time of a ``size``² bf16 matmul over an fp32 one on one core (best of ``repeats``; ~50 ms where emulated)."""
    # On one thread: where another process holds a core, a product split over every core waits for its
    # descheduled thread (one such bf16 timing read 7.9 ms against 0.2 ms on one thread, two runs beside it).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _matmul_seconds(torch.bfloat16, size, repeats) / _matmul_seconds(torch.float32, size, repeats)
    finally:
        torch.set_num_threads(threads)


@functools.cache
def native_bf16(device_type: str = "cpu") -> bool:
    """Whether ``device_type`` (``"cpu"`` or ``"cuda"``) runs bf16 natively, not emulated.

    CUDA: the GPU's own bf16 support. CPU: the flags say bf16 (where the OS shows them) *and* a
    timed matmul in bf16 is not much slower than in fp32 (in one of up to three tries).
    """
    if device_type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported(including_emulation=False)
    if device_type != "cpu":
        return False
    flags = cpu_bf16_flags()
    if flags is not None and not flags:
        return False
    # Up to three probes: a busy machine can stretch one, where emulation is slow every time.
    return any(bf16_to_fp32_time_ratio() <= NATIVE_BF16_MAX_RATIO for _ in range(PROBE_TRIES))


def device_name(device: torch.device | str) -> str:
    """The GPU's name on CUDA, the CPU's model otherwise."""
    device = torch.device(device)
    if device.type == "cuda" and torch.cuda.is_available():
        return torch.cuda.get_device_name(device)
    return cpu_model()


def resolve_amp(amp: str, device: torch.device | str) -> str:
    """The precision ``amp`` means on ``device``: ``"auto"`` becomes ``"bf16"`` where bf16 is native, else ``"none"``.

    An explicit ``"bf16"`` on a CPU that emulates it is kept, with a warning naming the slowdown.
    """
    if amp not in AMP_CHOICES:
        raise ValueError(f"amp must be one of {AMP_CHOICES}, got {amp!r}")
    device_type = torch.device(device).type
    if amp == "auto":
        resolved = "bf16" if native_bf16(device_type) else "none"
        logger.info("amp='auto' on %s (%s): %s", device_type, device_name(device), resolved)
        return resolved
    if amp == "bf16" and device_type == "cpu" and not native_bf16("cpu"):
        warnings.warn(
            f"amp='bf16' on a CPU without native bf16 ({cpu_model()}): its matmuls are emulated, "
            f"~{EMULATED_BF16_SLOWDOWN}x slower than fp32 where measured; use amp='auto' or 'none'.",
            stacklevel=3,
        )
    return amp
