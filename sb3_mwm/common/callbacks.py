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


class ProgressLines(BaseCallback):
    """Print a progress line at least every ``interval`` seconds: for output to a file or a pipe, where SB3's
    progress bar draws nothing.

    A line gives the policy steps done, their rate since the previous line, the time left at the rate
    since training started (the fast random steps excluded once learning has begun), the autoencoder's
    initialisation while it runs (MWM) and the mean return and success of the last finished episodes. A
    background thread prints it, so lines keep coming during long updates.

    :param interval: seconds between lines.
    :param file: where to print (standard output by default).
    """

    def __init__(self, interval: float = 60.0, file=None, verbose: int = 0):
        super().__init__(verbose)
        if not interval > 0:
            raise ValueError(f"interval must be > 0 seconds, got {interval!r}")
        self.interval, self.file = interval, file
        self._stop = None
        self._thread = None
        self._last = (0.0, 0)
        self._learning_start: tuple[float, int] | None = None

    def _on_training_start(self) -> None:
        import threading
        import time

        now = time.monotonic()
        self._start = (now, self.model.num_timesteps)
        self._last = self._start
        self._total = self.locals.get("total_timesteps", self.model._total_timesteps)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sb3_mwm-progress", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self.print_line()

    def _on_step(self) -> bool:
        if self._learning_start is None and self.model.num_timesteps >= self.model.learning_starts:
            import time

            self._learning_start = (time.monotonic(), self.model.num_timesteps)
        return True

    def _on_training_end(self) -> None:
        if self._stop is not None:
            self._stop.set()
            self._thread.join()
        self.print_line()

    def line(self) -> str:
        """The progress line for now."""
        import time

        model, now = self.model, time.monotonic()
        steps, total = model.num_timesteps, self._total
        last_time, last_steps = self._last
        rate = (steps - last_steps) / max(now - last_time, 1e-9)
        self._last = (now, steps)
        parts = [f"{steps:,}/{total:,} policy steps ({100 * steps / max(total, 1):.0f} %)", f"{rate:.1f} steps/s"]
        since_time, since_steps = self._learning_start or self._start
        overall = (steps - since_steps) / max(now - since_time, 1e-9)
        if steps < total and overall > 0:
            parts.append(f"~{(total - steps) / overall / 60:.0f} min left")
        init = getattr(model, "n_ae_updates", None)
        if init is not None and not model.ae_initialized and steps >= model.learning_starts:
            parts.append(f"autoencoder initialisation {init}/{model.config.ae_init_updates} updates")
        episodes = list(model.ep_info_buffer or [])[-10:]
        if episodes:
            mean_return = sum(info["r"] for info in episodes) / len(episodes)
            parts.append(f"last {len(episodes)} episodes: return {mean_return:.0f}")
            successes = list(model.ep_success_buffer or [])[-10:]  # booleans of the episodes that report one
            if successes:
                parts[-1] += f", success {sum(successes) / len(successes):.2f}"
        return " | ".join(parts)

    def print_line(self) -> None:
        """Print :meth:`line` (flushed, so that a file shows it at once)."""
        import sys

        print(self.line(), file=self.file or sys.stdout, flush=True)


def progress_arguments(interval: float = 60.0, stream=None) -> dict:
    """``learn()`` arguments that show progress: SB3's bar on a terminal, else :class:`ProgressLines` (at least
    one line every ``interval`` seconds), e.g. ``model.learn(10_000, **progress_arguments())``."""
    import sys

    stream = stream or sys.stdout
    if getattr(stream, "isatty", lambda: False)():
        return {"progress_bar": True}
    return {"callback": ProgressLines(interval, file=stream)}
