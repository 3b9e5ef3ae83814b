"""SB3 callbacks for looking at the agent."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Video

from sb3_mwm.common.visuals import rollout


class RolloutVideoCallback(BaseCallback):
    """Every ``every`` timesteps, log a deterministic evaluation episode as a video (``eval/rollout``).

    :param env: the evaluation env (its ``render()`` frames are recorded).
    :param every: timesteps between videos.
    :param fps: frames per second of the video.
    """

    def __init__(self, env: gym.Env, every: int = 10_000, fps: int = 20, verbose: int = 0):
        super().__init__(verbose)
        self.env, self.every, self.fps = env, every, fps
        self._next = every

    def _on_step(self) -> bool:
        if self.num_timesteps >= self._next:
            self._next += self.every
            episode = rollout(self.model, self.env, episodes=1, render=True)[0]
            frames = torch.from_numpy(np.moveaxis(episode["frames"], -1, 1)).float()[None] / 255.0
            self.logger.record("eval/rollout", Video(frames, self.fps), exclude=("stdout", "log", "json", "csv"))
            self.logger.record("eval/rollout_return", episode["return"])
        return True
