"""Meta-World tasks under the MWM paper's pixel protocol (appendix F)."""

from __future__ import annotations

import difflib
import importlib.metadata
import logging
import re
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_mwm.envs.rendering import PixelEnv, close_at_exit, set_fast_visuals

logger = logging.getLogger(__name__)

# The paper's camera: `corner2` moved to this position (appendix F). Meta-World 3.1.1 also ships
# it as `corner4`; the two render identical frames (checked in tests/test_envs.py).
CAMERA_NAME = "corner2"
CAMERA_POSITION = (0.75, 0.075, 0.7)

# Budgets in env steps (appendix F): easy 500K, medium 1M, hard 2M, very hard 3M.
_BUDGET_GROUPS = {
    500_000: (
        "button-press button-press-topdown button-press-topdown-wall button-press-wall coffee-button "
        "dial-turn door-close door-lock door-open door-unlock drawer-close drawer-open faucet-close "
        "faucet-open handle-press handle-press-side handle-pull handle-pull-side lever-pull plate-slide "
        "plate-slide-back plate-slide-back-side plate-slide-side reach reach-wall window-close "
        "window-open peg-unplug-side"
    ),
    1_000_000: (
        "basketball bin-picking box-close coffee-pull coffee-push hammer peg-insert-side push-wall "
        "soccer sweep sweep-into"
    ),
    2_000_000: "assembly hand-insert pick-out-of-hole pick-place push push-back",
    3_000_000: "shelf-place disassemble stick-pull stick-push pick-place-wall",
}
METAWORLD_BUDGETS: dict[str, int] = {task: budget for budget, names in _BUDGET_GROUPS.items() for task in names.split()}
METAWORLD_TASKS: tuple[str, ...] = tuple(sorted(METAWORLD_BUDGETS))
_warned_v3 = False


def task_to_camel(task: str) -> str:
    """``"peg-insert-side"`` -> ``"PegInsertSide"``."""
    return "".join(part.capitalize() for part in task.split("-"))


def env_id(task: str) -> str:
    """Gymnasium id of a Meta-World task: ``"push"`` -> ``"MetaWorldPush-v2"``."""
    return f"MetaWorld{task_to_camel(task)}-v2"


def camel_to_task(camel: str) -> str:
    """``"PegInsertSide"`` -> ``"peg-insert-side"``."""
    return re.sub(r"(?<!^)(?=[A-Z])", "-", camel).lower()


def _check_task(task: str) -> str:
    task = task.replace("_", "-").lower()
    if task.endswith("-v2") or task.endswith("-v3"):
        task = task[:-3]
    if task not in METAWORLD_BUDGETS:
        close = difflib.get_close_matches(task, METAWORLD_TASKS, n=3)
        hint = f" Did you mean: {', '.join(close)}?" if close else ""
        raise ValueError(f"Unknown Meta-World task {task!r}.{hint} Known tasks: {', '.join(METAWORLD_TASKS)}")
    return task


class MetaWorldEnv(PixelEnv):
    """A Meta-World v3 task with the MWM paper's pixel protocol.

    64x64 RGB frames (uint8, HWC) from the moved ``corner2`` camera, action repeat 2 (rewards summed,
    success OR-ed over the repeats), 250 policy steps (500 env steps) per episode ending with
    ``truncated=True``, object and goal positions re-randomised at every reset and reproducible from
    ``reset(seed=...)``. ``info["success"]`` is given every step; ``info["is_success"]`` at the last
    step says whether the episode succeeded at any step (SB3's ``EvalCallback`` reads it).

    PyPI ships only Meta-World v3 (``push-v3``): the v2 physics the paper used cannot be installed, so
    these envs run the v3 tasks under the v2 paper's protocol.

    :param task: task name, e.g. ``"push"`` or ``"peg-insert-side"``.
    :param action_repeat: env steps per policy step.
    :param episode_length: policy steps per episode.
    :param size: observation (height, width).
    :param fast_render: turn off shadows and multisampling (5-8x faster on a CPU, not the paper's look).
    :param render_size: (height, width) of ``render()`` frames, e.g. larger for videos.
    :param render_mode: only ``"rgb_array"``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 40}

    def __init__(
        self,
        task: str = "push",
        action_repeat: int = 2,
        episode_length: int = 250,
        size: tuple[int, int] = (64, 64),
        fast_render: bool = False,
        render_size: tuple[int, int] | None = None,
        render_mode: str | None = "rgb_array",
    ):
        self.task = _check_task(task)
        try:
            import metaworld
            import mujoco
        except ImportError as error:  # pragma: no cover - exercised only without the extra
            raise gym.error.DependencyNotInstalled(
                "Meta-World envs need `pip install 'sb3-mwm[metaworld]'` (metaworld==3.1.1, mujoco==3.3.0)."
            ) from error
        global _warned_v3
        if not _warned_v3:
            logger.warning(
                "MetaWorld*-v2 ids run Meta-World %s (v3 physics; v2 is not installable from PyPI) "
                "under the MWM paper's v2 protocol.",
                importlib.metadata.version("metaworld"),
            )
            _warned_v3 = True
        self._mujoco = mujoco
        env_cls = metaworld.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{self.task}-v3-goal-observable"]
        self._env = env_cls()
        # Re-randomise object and goal positions at every reset from the env's own np_random, so that
        # reset(seed=...) reproduces them (the official code sets _freeze_rand_vec=False as well).
        self._env._freeze_rand_vec = False
        self._env.seeded_rand_vec = True
        self._env.max_path_length = episode_length * action_repeat
        model = self._env.model
        camera_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA_NAME)
        model.cam_pos[camera_id] = CAMERA_POSITION
        if fast_render:
            set_fast_visuals(model)
        self.action_repeat = action_repeat
        self.episode_length = episode_length
        self.size = tuple(size)
        self.render_size = tuple(render_size) if render_size is not None else self.size
        self.fast_render = fast_render
        self.render_mode = render_mode
        self.observation_space = spaces.Box(0, 255, (*self.size, 3), dtype=np.uint8)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)
        self._renderers: dict[tuple[int, int], Any] = {}
        self._step = 0
        self._episode_success = False
        self._frame: np.ndarray | None = None

    def _render_frame(self, size: tuple[int, int]) -> np.ndarray:
        renderer = self._renderers.get(size)
        if renderer is None:
            renderer = self._mujoco.Renderer(self._env.model, height=size[0], width=size[1])
            self._renderers[size] = renderer
            close_at_exit(self)  # after the GL context exists, so our exit hook runs before its teardown
        renderer.update_scene(self._env.data, camera=CAMERA_NAME)
        # mujoco.Renderer returns the camera's true image, in which v3's corner cameras look upside
        # down. The authors' mujoco-py returned OpenGL's bottom-up buffer unflipped, so their frames
        # were this image flipped vertically: we reproduce exactly that view (upright, arm on the right).
        return np.ascontiguousarray(np.flipud(renderer.render()))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.seed(seed)
        state, _ = self._env.reset()
        # The camera moved in the model; refresh the derived camera pose before the first frame.
        self._mujoco.mj_forward(self._env.model, self._env.data)
        self._step = 0
        self._episode_success = False
        self._frame = self._render_frame(self.size)
        return self._frame, {"success": False, "state": state.astype(np.float32)}

    def step(self, action):
        if self._frame is None:
            raise RuntimeError("Call reset() before step().")
        if self._step >= self.episode_length:
            raise RuntimeError("The episode is over (truncated=True was returned): call reset().")
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        total_reward, success = 0.0, False
        for _ in range(self.action_repeat):
            state, reward, _, _, info = self._env.step(action)
            total_reward += float(reward)
            success = success or bool(info["success"])
        self._step += 1
        self._episode_success = self._episode_success or success
        truncated = self._step >= self.episode_length
        self._frame = self._render_frame(self.size)
        info = {"success": success, "state": np.asarray(state, dtype=np.float32)}
        if truncated:
            info["is_success"] = self._episode_success
        return self._frame, total_reward, False, truncated, info

    def close(self):
        """Release the GL contexts (renderers are re-created if the env is used again)."""
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
