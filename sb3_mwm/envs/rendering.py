"""Headless MuJoCo rendering shared by the Meta-World and DMC wrappers."""

from __future__ import annotations

import atexit
import os
import weakref

import gymnasium as gym
import numpy as np

# EGL works headless with Mesa (llvmpipe) as a fresh Debian machine comes; users may pick osmesa.
os.environ.setdefault("MUJOCO_GL", "egl")


def set_fast_visuals(model) -> None:
    """Turn off shadows and multisampling on a MuJoCo model (5-8x faster software rendering).

    Must be called before the first render context is created for ``model``: both settings are
    read when the offscreen buffers are allocated.
    """
    model.vis.quality.shadowsize = 0
    model.vis.quality.offsamples = 0


_open_envs: weakref.WeakSet = weakref.WeakSet()


def close_at_exit(env) -> None:
    """Close ``env`` at interpreter exit if the user did not.

    A ``mujoco.Renderer`` finalised during interpreter teardown raises EGL errors (its GL context
    outlives the display); closing live envs from an ``atexit`` hook releases them in order.
    """
    _open_envs.add(env)
    # atexit runs hooks last-in first-out: re-registering puts ours before the EGL teardown that
    # dm_control (imported later) registers, so renderers are freed while the display still exists.
    atexit.unregister(_close_open_envs)
    atexit.register(_close_open_envs)


def _close_open_envs() -> None:
    for env in list(_open_envs):
        try:
            env.close()
        except Exception:  # noqa: BLE001 - best effort at exit
            pass


class PixelEnv(gym.Env):
    """Base of the MuJoCo pixel wrappers: ``render()`` returns the current frame at ``render_size``.

    Subclasses set ``size``, ``render_size`` and ``_frame`` and implement ``_render_frame(size)``.
    """

    size: tuple[int, int]
    render_size: tuple[int, int]
    _frame: np.ndarray | None = None

    def _render_frame(self, size: tuple[int, int]) -> np.ndarray:
        raise NotImplementedError

    def render(self):
        """The current frame at ``render_size`` (RGB uint8)."""
        if self._frame is None:
            raise RuntimeError("Call reset() before render().")
        if self.render_size == self.size:
            return self._frame.copy()
        return self._render_frame(self.render_size)
