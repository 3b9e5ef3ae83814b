"""Helpers: parameter counts of a model's components, and the CPU allocator tuning."""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

from torch import nn

from sb3_mwm.common.layers import count_parameters


def parameter_counts(model) -> dict[str, int]:
    """Parameters per component of an MWM/DreamerV2 model or policy, with totals.

    ``total`` counts every network including the target critic; ``total_without_target`` leaves the
    target critic out (the figure the authors' code reports).
    """
    policy = getattr(model, "policy", model)
    components: dict[str, nn.Module] = {}
    if hasattr(policy, "autoencoder"):
        components["autoencoder"] = policy.autoencoder
    world_model, actor_critic = policy.world_model, policy.actor_critic
    components.update(
        {
            "world_model.encoder": world_model.encoder,
            "world_model.rssm": world_model.rssm,
            "world_model.decoder": world_model.decoder,
            "world_model.heads": nn.ModuleList(
                [m for m in (world_model.reward_head, world_model.discount_head) if m is not None]
            ),
            "actor": actor_critic.actor,
            "critic": actor_critic.critic,
            "target_critic": actor_critic.target_critic,
        }
    )
    counts = {name: count_parameters(module) for name, module in components.items()}
    counts["total"] = sum(counts.values())
    counts["total_without_target"] = counts["total"] - counts["target_critic"]
    return counts


def format_parameter_counts(counts: dict[str, int]) -> str:
    """A two-column text table of :func:`parameter_counts`, in millions."""
    width = max(map(len, counts))
    return "\n".join(f"{name:<{width}}  {value / 1e6:8.2f} M" for name, value in counts.items())


_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4  # glibc's mallopt parameters
_malloc_tuned = False


def tune_cpu_malloc() -> bool:
    """Keep freed memory in the process instead of returning it to the OS (glibc ``mallopt``).

    PyTorch's CPU allocator is glibc's malloc: every activation above 32 MiB is a fresh ``mmap``
    that the kernel zero-fills page by page, and freed heap tops are trimmed back. A training step
    allocates and frees gigabytes, so it spent about half its time in page faults on the development
    machine. Equivalent to ``MALLOC_MMAP_MAX_=0 MALLOC_TRIM_THRESHOLD_=<huge>`` in the environment,
    but done at run time. The cost: the process keeps its peak memory. Returns whether it applied
    (glibc only; a no-op elsewhere and when already done).
    """
    global _malloc_tuned
    if _malloc_tuned:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl or another libc without mallopt
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    # -1 as the trim threshold disables trimming (mallopt(3)); no mmap'ed chunks at all.
    _malloc_tuned = bool(mallopt(_M_TRIM_THRESHOLD, -1)) and bool(mallopt(_M_MMAP_MAX, 0))
    return _malloc_tuned
