"""A tiny pixel task for learning tests: move a white dot onto the red goal in the middle of the frame."""

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class PixelPointMass(gym.Env):
    """64x64 RGB frames of a point in [-1, 1]^2; actions move it by up to ``speed``; reward -distance.

    The goal sits at the centre; the point starts uniformly at random. Episodes last ``episode_length``
    steps and end with ``truncated=True``. A random policy earns about -0.8 per step, a good one near 0.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, episode_length: int = 50, speed: float = 0.2, render_mode: str | None = "rgb_array"):
        self.episode_length, self.speed, self.render_mode = episode_length, speed, render_mode
        self.observation_space = spaces.Box(0, 255, (64, 64, 3), np.uint8)
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)
        self._position = np.zeros(2)
        self._step = 0
        self._grid = np.mgrid[0:64, 0:64].astype(np.float64)

    def _frame(self) -> np.ndarray:
        # The point is drawn as a wide soft blob: every 8x8 token changes when it moves, so the
        # autoencoder's features carry its position clearly (a few-pixel dot would touch 1-2 tokens).
        frame = np.zeros((64, 64, 3), np.uint8)
        centre = (np.array([1 - self._position[1], self._position[0] + 1]) * 31.5)[:, None, None]
        distance2 = ((self._grid - centre) ** 2).sum(0)
        frame[..., 1] = (255 * np.exp(-distance2 / (2 * 12.0**2))).astype(np.uint8)
        frame[28:36, 28:36, 0] = 255  # the goal
        return frame

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._position = self.np_random.uniform(-1, 1, 2)
        self._step = 0
        return self._frame(), {}

    def step(self, action):
        action = np.clip(np.asarray(action, np.float64), -1, 1)
        self._position = np.clip(self._position + self.speed * action, -1, 1)
        self._step += 1
        reward = -float(np.linalg.norm(self._position))
        truncated = self._step >= self.episode_length
        return self._frame(), reward, False, truncated, {"is_success": reward > -0.15} if truncated else {}

    def render(self):
        return self._frame()
