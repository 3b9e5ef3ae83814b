"""DeepMind Control Suite tasks from pixels (the paper's appendix F)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_mwm.envs.rendering import PixelEnv, close_at_exit, set_fast_visuals

# The standard pixel benchmark, as (domain, task); ids are DMC<Domain><Task>-v0.
DMC_TASKS: dict[str, tuple[str, str]] = {
    "AcrobotSwingup": ("acrobot", "swingup"),
    "CartpoleBalance": ("cartpole", "balance"),
    "CartpoleBalanceSparse": ("cartpole", "balance_sparse"),
    "CartpoleSwingup": ("cartpole", "swingup"),
    "CartpoleSwingupSparse": ("cartpole", "swingup_sparse"),
    "CheetahRun": ("cheetah", "run"),
    "CupCatch": ("ball_in_cup", "catch"),
    "FingerSpin": ("finger", "spin"),
    "FingerTurnEasy": ("finger", "turn_easy"),
    "FingerTurnHard": ("finger", "turn_hard"),
    "HopperHop": ("hopper", "hop"),
    "HopperStand": ("hopper", "stand"),
    "PendulumSwingup": ("pendulum", "swingup"),
    "QuadrupedRun": ("quadruped", "run"),
    "QuadrupedWalk": ("quadruped", "walk"),
    "ReacherEasy": ("reacher", "easy"),
    "ReacherHard": ("reacher", "hard"),
    "WalkerRun": ("walker", "run"),
    "WalkerStand": ("walker", "stand"),
    "WalkerWalk": ("walker", "walk"),
}

# DreamerV2 renders quadruped from camera 2 (a tracking camera); every other domain from camera 0.
_DEFAULT_CAMERA = {"quadruped": 2}


class DMCEnv(PixelEnv):
    """A DeepMind Control Suite task as a pixel ``gym.Env``.

    64x64 RGB frames (uint8, HWC) from the domain's default camera, action repeat 2 (rewards
    summed), float32 actions in [-1, 1] rescaled to the task's bounds, 1 000 env steps per episode
    (500 policy steps with action repeat 2) ending with ``truncated=True``.

    :param domain: suite domain, e.g. ``"walker"``.
    :param task: suite task, e.g. ``"walk"``.
    :param action_repeat: env steps per policy step.
    :param size: observation (height, width).
    :param camera: camera id; ``None`` picks DreamerV2's (2 for quadruped, else 0).
    :param fast_render: turn off shadows and multisampling (faster on a CPU, not the paper's look).
    :param render_size: (height, width) of ``render()`` frames.
    :param render_mode: only ``"rgb_array"``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}

    def __init__(
        self,
        domain: str = "walker",
        task: str = "walk",
        action_repeat: int = 2,
        size: tuple[int, int] = (64, 64),
        camera: int | None = None,
        fast_render: bool = False,
        render_size: tuple[int, int] | None = None,
        render_mode: str | None = "rgb_array",
    ):
        try:
            from dm_control import suite
        except ImportError as error:  # pragma: no cover - exercised only without the extra
            raise gym.error.DependencyNotInstalled(
                "DMC envs need `pip install 'sb3-mwm[dmc]'` (dm-control==1.0.28, mujoco==3.3.0)."
            ) from error
        if (domain, task) not in suite.ALL_TASKS:
            raise ValueError(f"Unknown DMC task {domain}-{task}; known: {sorted(suite.ALL_TASKS)}")
        self.domain, self.task = domain, task
        self._env = suite.load(domain, task, task_kwargs={"random": None})
        if fast_render:
            set_fast_visuals(self._env.physics.model)
        self.action_repeat = action_repeat
        self.size = tuple(size)
        self.render_size = tuple(render_size) if render_size is not None else self.size
        self.camera = _DEFAULT_CAMERA.get(domain, 0) if camera is None else camera
        self.render_mode = render_mode
        spec = self._env.action_spec()
        self._action_low = spec.minimum.astype(np.float64)
        self._action_high = spec.maximum.astype(np.float64)
        self.observation_space = spaces.Box(0, 255, (*self.size, 3), dtype=np.uint8)
        self.action_space = spaces.Box(-1.0, 1.0, spec.shape, dtype=np.float32)
        self._frame: np.ndarray | None = None
        self._done = True

    def _render_frame(self, size: tuple[int, int]) -> np.ndarray:
        if self._env.physics._contexts is None:
            close_at_exit(self)  # the GL context is made by this render: our exit hook must run before its teardown
        return self._env.physics.render(height=size[0], width=size[1], camera_id=self.camera)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        # The task draws its initial state from its own RandomState: seed it from ours.
        self._env.task._random = np.random.RandomState(int(self.np_random.integers(2**31)))
        self._env.reset()
        self._done = False
        self._frame = self._render_frame(self.size)
        return self._frame, {}

    def step(self, action):
        if self._done:
            raise RuntimeError("Call reset() before step() (the episode is over or never started).")
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        action = self._action_low + (action + 1.0) * 0.5 * (self._action_high - self._action_low)
        total_reward, terminated, truncated = 0.0, False, False
        for _ in range(self.action_repeat):
            time_step = self._env.step(action)
            total_reward += float(time_step.reward or 0.0)
            if time_step.last():
                # A zero discount marks a true terminal state; the suite's time limit keeps discount 1.
                terminated = time_step.discount == 0.0
                truncated = not terminated
                break
        self._done = terminated or truncated
        self._frame = self._render_frame(self.size)
        return self._frame, total_reward, terminated, truncated, {}

    def close(self):
        """Release the GL contexts (they are re-created if the env is used again)."""
        physics = self._env.physics
        if physics._contexts is not None:
            physics._free_rendering_contexts()
