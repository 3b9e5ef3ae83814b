"""The SB3 algorithm shared by MWM and DreamerV2: env checks, sequence replay, schedule, saving."""

from __future__ import annotations

import os
import pathlib
import time
from collections import defaultdict
from typing import Any, ClassVar

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, RolloutReturn, TrainFreq, TrainFrequencyUnit
from stable_baselines3.common.utils import should_collect_more_steps
from stable_baselines3.common.vec_env import VecEnv

from sb3_mwm.common.buffers import SequenceReplayBuffer
from sb3_mwm.common.config import MWMConfig, get_config
from sb3_mwm.common.precision import device_name
from sb3_mwm.common.utils import tune_cpu_malloc
from sb3_mwm.envs import suite_of

IMAGE_SIZE = 64


def _env_id(env: Any) -> str | None:
    if isinstance(env, str):
        return env
    if isinstance(env, VecEnv):
        try:
            spec = env.get_attr("spec", [0])[0]
        except AttributeError:
            return None
        return getattr(spec, "id", None)
    spec = getattr(env, "spec", None)
    return getattr(spec, "id", None)


def preset_for(env: Any) -> str:
    """The suite preset for an env (id or instance): ``metaworld``, ``dmc`` or ``rlbench``.

    Unknown envs get the paper's default (Meta-World) settings.
    """
    return suite_of(_env_id(env) or "") or "metaworld"


def check_spaces(
    observation_space: spaces.Space, action_space: spaces.Space, image_key: str = "image", name: str = "MWM"
) -> str | None:
    """Raise a clear error unless the spaces are 64x64 RGB uint8 frames and continuous actions.

    Returns the Dict key of the image (``None`` for a Box observation space).
    """
    key = None
    space = observation_space
    if isinstance(space, spaces.Dict):
        if image_key not in space.spaces:
            raise ValueError(
                f"The observation space is a Dict without an {image_key!r} entry (keys: {list(space.spaces)}): "
                f"{name} learns from pixels; pass image_key='<your image key>'."
            )
        key, space = image_key, space.spaces[image_key]
    if not isinstance(space, spaces.Box) or len(space.shape) != 3:
        raise ValueError(
            f"{name} learns from 64x64 RGB images, but the observation space is {observation_space}: "
            "wrap a state-based env with a renderer (e.g. gymnasium.wrappers.AddRenderObservation)."
        )
    channels_first = space.shape[0] == 3 and space.shape[-1] != 3
    height, width, channels = (space.shape[1], space.shape[2], space.shape[0]) if channels_first else space.shape
    if space.dtype != np.uint8:
        raise ValueError(f"{name} expects uint8 frames in [0, 255], got dtype {space.dtype}.")
    if (height, width, channels) != (IMAGE_SIZE, IMAGE_SIZE, 3):
        raise ValueError(
            f"{name} expects 64x64x3 RGB frames, got {(height, width, channels)} (H, W, C): resize them with "
            "gymnasium.wrappers.ResizeObservation(env, (64, 64)) (and keep 3 colour channels)."
        )
    if not isinstance(action_space, spaces.Box):
        raise ValueError(
            f"{name} needs a continuous (Box) action space, got {action_space}: the actor learns by "
            "backpropagating returns through the dynamics, which needs continuous actions."
        )
    if not (np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high))):
        raise ValueError(f"The action space must be bounded, got {action_space}.")
    return key


class DreamerAlgorithm(OffPolicyAlgorithm):
    """Base of :class:`~sb3_mwm.MWM` and :class:`~sb3_mwm.DreamerV2` (see there for the parameters)."""

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {}
    default_policy: ClassVar[str] = ""
    # The algorithm's own settings, applied over the suite preset and under the user's overrides.
    config_defaults: ClassVar[dict[str, Any]] = {}
    policy: Any

    def __init__(
        self,
        policy: str | type[BasePolicy] | GymEnv | None = None,
        env: GymEnv | str | None = None,
        preset: str | None = None,
        buffer_size: int | None = None,
        learning_starts: int | None = None,
        batch_size: int | None = None,
        train_freq: int | tuple[int, str] | None = None,
        gradient_steps: int = 1,
        replay_storage: str = "auto",
        replay_dir: str | None = None,
        image_key: str = "image",
        log_update_time: bool | None = None,
        tune_malloc: bool = True,
        log_images_every: int = 0,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: torch.device | str = "auto",
        _init_setup_model: bool = True,
        **config_overrides: Any,
    ):
        # MWM("MetaWorldPush-v2") and MWM(env): the env comes first and the policy defaults.
        if env is None and policy is not None and not (isinstance(policy, type) or policy in self.policy_aliases):
            policy, env = None, policy
        policy = policy if policy is not None else self.default_policy
        preset = preset or preset_for(env)
        config = get_config(preset, **{**self.preset_defaults(preset), **config_overrides})
        # SB3's arguments keep their meaning; left out, they come from the preset.
        config = config.replace(
            buffer_size=config.buffer_size if buffer_size is None else buffer_size,
            learning_starts=config.learning_starts if learning_starts is None else learning_starts,
            batch_size=config.batch_size if batch_size is None else batch_size,
        )
        self.config: MWMConfig = config
        self.replay_storage = replay_storage
        self.replay_dir = replay_dir
        self.image_key: str | None = image_key
        self.log_update_time = log_update_time
        self.tune_malloc = tune_malloc
        self.log_images_every = log_images_every
        super().__init__(
            policy,
            env,
            learning_rate=config.model_lr,
            buffer_size=config.buffer_size,
            learning_starts=config.learning_starts,
            batch_size=config.batch_size,
            tau=1.0,
            gamma=config.gamma,
            train_freq=config.train_every if train_freq is None else train_freq,
            gradient_steps=gradient_steps,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=True,
            monitor_wrapper=True,
            seed=seed,
            sde_support=False,
            supported_action_spaces=None,
        )
        if self.env is not None:
            self.image_key = check_spaces(self.observation_space, self.action_space, image_key, type(self).__name__)
        self.n_model_updates = 0
        self.n_behavior_updates = 0
        self.n_pretrain_updates = 0
        self._rssm_state = None
        self._episode_start_flags: np.ndarray | None = None
        if _init_setup_model:
            self._setup_model()

    # --- construction ---
    @classmethod
    def preset_defaults(cls, preset: str) -> dict[str, Any]:
        """The algorithm's own settings over a preset's (``config_defaults``); explicit overrides win over both."""
        return dict(cls.config_defaults)

    def _setup_model(self) -> None:
        if self.config.amp == "fp16" and self.device.type != "cuda":
            raise ValueError(f"amp='fp16' needs a CUDA device (this model is on {self.device}); on CPU use amp='bf16'.")
        if getattr(self, "tune_malloc", True) and self.device.type == "cpu":
            tune_cpu_malloc()  # halves a CPU update's time (page faults); see its docstring
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self.policy = self.policy_class(
            self.observation_space,
            self.action_space,
            self.lr_schedule,
            config=self.config,
            image_key=self.image_key,
            **self.policy_kwargs,
        ).to(self.device)
        if self.config.amp == "auto" and self.verbose >= 1:
            print(f"amp='auto' on {device_name(self.device)}: {self.policy.amp}")
        self._convert_train_freq()
        self.replay_buffer = None  # allocated on first use (learn / load_replay_buffer), not for evaluation

    def _make_replay_buffer(self) -> SequenceReplayBuffer:
        # Built from saved attributes only (spaces, n_envs), so a model loaded without an env can load a replay.
        return SequenceReplayBuffer(
            self.buffer_size,
            self.observation_space,
            self.action_space,
            n_envs=self.n_envs,
            prioritize_ends=self.config.prioritize_ends,
            storage=self.replay_storage,
            directory=self.replay_dir,
            image_key=self.image_key,
            seed=self.seed,
            device=self.device,
        )

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_rssm_state", "_episode_start_flags"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", *(f"policy.{name}" for name in self.policy.optimizer_names())], []

    # --- replay persistence ---
    def save_replay_buffer(self, path: str | os.PathLike) -> None:
        """Save the sequence replay (unfinished episodes included) to the folder ``path``."""
        if self.replay_buffer is None:
            raise ValueError("There is no replay buffer yet: call learn() first.")
        self.replay_buffer.save(path)

    def load_replay_buffer(self, path: str | os.PathLike, truncate_last_traj: bool = True) -> None:
        """Load a replay saved by :meth:`save_replay_buffer` (the env's next steps start new episodes)."""
        if not pathlib.Path(path).is_dir():
            raise FileNotFoundError(f"No saved replay folder at {path}")
        if self.replay_buffer is None:
            self.replay_buffer = self._make_replay_buffer()
        self.replay_buffer.load(path)
        if truncate_last_traj:
            self.replay_buffer.start_new_episodes()

    # --- acting ---
    def _setup_learn(
        self, total_timesteps, callback=None, reset_num_timesteps=True, tb_log_name="run", progress_bar=False
    ):
        env_will_reset = reset_num_timesteps or self._last_obs is None
        if self.replay_buffer is None:
            self.replay_buffer = self._make_replay_buffer()
        result = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if env_will_reset or self._episode_start_flags is None:
            # The env was reset: every env starts a new episode (in the replay and in the RSSM state).
            self.replay_buffer.start_new_episodes()
            self._episode_start_flags = np.ones(self.n_envs, bool)
            self._rssm_state = self.policy.initial_state(self.n_envs)
        return result

    def learn(
        self,
        total_timesteps: int,
        callback=None,
        log_interval: int = 4,
        tb_log_name: str = "run",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ):
        """Train for ``total_timesteps`` policy steps (each ``action_repeat`` env steps)."""
        try:
            return super().learn(
                total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar
            )
        except KeyboardInterrupt:
            # Leave a consistent model behind: it can be saved, and learn() resumed.
            if self.verbose:
                print(f"Interrupted at {self.num_timesteps} timesteps; the model can be saved and resumed.")
            raise

    def _sample_action(self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1):
        if self.num_timesteps < learning_starts:
            unscaled = np.array([self.action_space.sample() for _ in range(n_envs)])
            return unscaled, self.policy.scale_action(unscaled)
        frames, _ = self.policy.frames_from_obs(self._last_obs)
        buffer_action, self._rssm_state = self.policy.act(
            frames, self._rssm_state, self._episode_start_flags, deterministic=False
        )
        self._episode_start_flags[:] = False
        return self.policy.unscale_action(buffer_action), buffer_action

    def collect_rollouts(
        self,
        env: VecEnv,
        callback: BaseCallback,
        train_freq: TrainFreq,
        replay_buffer: ReplayBuffer,
        action_noise: ActionNoise | None = None,
        learning_starts: int = 0,
        log_interval: int | None = None,
    ) -> RolloutReturn:
        """SB3's loop, except that each step is stored before the callbacks run.

        A callback that stops training therefore never leaves a gap in the sequence replay.
        """
        self.policy.set_training_mode(False)
        steps, episodes = 0, 0
        if train_freq.unit == TrainFrequencyUnit.EPISODE and env.num_envs > 1:
            raise ValueError("Episodic train_freq needs a single env; use steps with several envs.")
        callback.on_rollout_start()
        while should_collect_more_steps(train_freq, steps, episodes):
            actions, buffer_actions = self._sample_action(learning_starts, action_noise, env.num_envs)
            new_obs, rewards, dones, infos = env.step(actions)
            self.num_timesteps += env.num_envs
            steps += 1
            self._store_transition(replay_buffer, buffer_actions, new_obs, rewards, dones, infos)
            self._episode_start_flags |= dones
            callback.update_locals(locals())
            if not callback.on_step():
                return RolloutReturn(steps * env.num_envs, episodes, continue_training=False)
            self._update_info_buffer(infos, dones)
            self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
            self._on_step()
            for done in dones:
                if done:
                    episodes += 1
                    self._episode_num += 1
                    if log_interval is not None and self._episode_num % log_interval == 0:
                        self.dump_logs()
        callback.on_rollout_end()
        return RolloutReturn(steps * env.num_envs, episodes, continue_training=True)

    # --- training ---
    def _to_device(self, arrays: dict[str, np.ndarray | torch.Tensor]) -> dict[str, torch.Tensor]:
        """One pinned host-to-device copy per array (none for a device replay's tensors); frames stay
        uint8 until the device normalises them."""
        pin = self.device.type == "cuda"
        out = {}
        for name, array in arrays.items():
            tensor = array  # replay_storage="device": already there
            if not isinstance(array, torch.Tensor):
                tensor = torch.from_numpy(np.ascontiguousarray(array))
                tensor = (tensor.pin_memory() if pin else tensor).to(self.device, non_blocking=pin)
            out[name] = tensor.float() if tensor.dtype == torch.bool else tensor  # flags: 1 byte each in transit
        return out

    def _timed(self, name: str, timings: dict[str, float], fn, *args):
        """``fn(*args)`` in a profiler scope ``sb3_mwm.<name>``, its time added to ``timings[name]`` (ms)."""
        # The scope costs microseconds without a profiler; with one (torch.profiler, benchmarks/throughput.py
        # --products) it tells the AE, world-model and actor-critic updates apart, backward included.
        with torch.profiler.record_function(f"sb3_mwm.{name}"):
            if not (self.log_update_time if self.log_update_time is not None else self.device.type != "cuda"):
                return fn(*args)
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
            start = time.perf_counter()
            result = fn(*args)
            if self.device.type == "cuda":
                torch.cuda.synchronize(self.device)
        timings[name] += 1000 * (time.perf_counter() - start)
        return result

    def _model_and_behavior_update(self, timings: dict[str, float]) -> dict[str, torch.Tensor]:
        sample = self.replay_buffer.sample(self.batch_size, self.config.batch_length)
        batch = self._to_device(sample._asdict())
        post, metrics = self._timed("model", timings, self.policy.world_model_update, batch)
        terminal = batch["is_terminal"] if self.config.discount_head else None
        metrics.update(self._timed("behavior", timings, self.policy.behavior_update, post, terminal))
        self.n_model_updates += 1
        self.n_behavior_updates += 1
        return metrics

    def _train_iteration(self, timings: dict[str, float]) -> dict[str, torch.Tensor]:
        """One training iteration (subclasses add their own updates)."""
        return self._model_and_behavior_update(timings)

    def _before_training(self) -> None:
        """Runs before the first iteration: ``pretrain_updates`` world-model and actor-critic updates on the
        random-exploration data (DreamerV2's ``pretrain``); MWM runs its AE initialisation first."""
        remaining = self.config.pretrain_updates - self.n_pretrain_updates
        if remaining <= 0:
            return
        if self.verbose:
            print(f"Pretraining the world model and actor-critic with {remaining} updates")

        def update(timings: dict[str, float]) -> dict[str, torch.Tensor]:
            metrics = self._model_and_behavior_update(timings)
            self.n_pretrain_updates += 1
            return metrics

        self._repeat_updates(update, remaining, "pretrain")

    def _repeat_updates(self, update, count: int, prefix: str, progress: str | None = None) -> None:
        """``count`` calls of ``update(timings)`` before training (DreamerV2's pretraining, MWM's AE
        initialisation): the weights checked for finiteness every 100 updates and after the last, whose
        metrics are logged as ``train/<prefix>_<key>``; with ``verbose``, ``progress`` (a metric's name)
        is printed ten times along the way."""
        timings: dict[str, float] = defaultdict(float)
        last: dict[str, torch.Tensor] = {}
        for i in range(count):
            last = update(timings)
            if (i + 1) % 100 == 0 or i + 1 == count:
                self.policy.check_finite()
            if progress and self.verbose >= 1 and (i + 1) % max(count // 10, 1) == 0:
                print(f"  {prefix} {i + 1}/{count}: {progress} {float(last[progress]):.4f}")
        for key, value in last.items():
            self.logger.record(f"train/{prefix}_{key}", float(value))

    def train(self, gradient_steps: int, batch_size: int) -> None:
        """``gradient_steps`` training iterations; every returned metric is logged under ``train/``."""
        self.policy.set_training_mode(True)
        self._before_training()
        timings: dict[str, float] = defaultdict(float)
        collected: dict[str, list[torch.Tensor]] = defaultdict(list)
        for _ in range(gradient_steps):
            for key, value in self._train_iteration(timings).items():
                collected[key].append(value)
        self.policy.check_finite()  # the only host sync of the updates, besides the metrics below
        every = self.log_images_every
        if every and (self._n_updates + gradient_steps) // every > self._n_updates // every:
            self.log_images()
        self._n_updates += gradient_steps
        self._record(collected, timings, gradient_steps)

    def image_batch(self, sequences: int = 4, length: int = 50) -> dict[str, torch.Tensor]:
        """A (B, T) replay batch on the device for pictures (T capped by the replay's contents)."""
        length = min(length, int(self.replay_buffer.count.max()))
        return self._to_device(self.replay_buffer.sample(sequences, length)._asdict())

    def log_images(self) -> None:
        """Log the world model's open-loop predictions (5 frames observed, the rest imagined) as a video."""
        from stable_baselines3.common.logger import Video

        from sb3_mwm.common.visuals import prediction_video

        self.policy.set_training_mode(False)
        out = self.policy.open_loop(self.image_batch(), context=5)
        video = prediction_video(out["true"], out["predicted"]).cpu()
        self.logger.record("images/open_loop", Video(video, fps=10), exclude=("stdout", "log", "json", "csv"))
        self.policy.set_training_mode(True)

    def _record(self, collected: dict[str, list[torch.Tensor]], timings: dict[str, float], iterations: int) -> None:
        if collected:
            keys = list(collected)
            means = torch.stack([torch.stack(collected[k]).float().mean() for k in keys]).cpu().tolist()  # one sync
            for key, value in zip(keys, means):
                self.logger.record(f"train/{key}", value)
        # Update times per iteration, averaged over every train() call since the last dump (a call is
        # one iteration when train_every > 0, so the last call alone would be a one-iteration sample).
        for name, total in timings.items():
            self.logger.record_mean(f"train/time_{name}_ms", total / max(iterations, 1))
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = False, sample_posterior=None):
        """Actions (and the next RSSM state) for observations; see ``DreamerPolicy.predict``."""
        return self.policy.predict(observation, state, episode_start, deterministic, sample_posterior)
