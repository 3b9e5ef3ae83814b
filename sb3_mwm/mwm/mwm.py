"""Masked World Models (Seo et al., CoRL 2022) as a Stable-Baselines3 algorithm."""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from stable_baselines3.common.policies import BasePolicy

from sb3_mwm.common.algorithm import DreamerAlgorithm
from sb3_mwm.mwm.policies import MWMPolicy


class MWM(DreamerAlgorithm):
    """Masked World Models for Visual Control.

    Paper: Seo, Hafner, Liu, Liu, James, Lee, Abbeel, *Masked World Models for Visual Control*,
    CoRL 2022, https://arxiv.org/abs/2206.14244. Reference code (TensorFlow):
    https://github.com/younggyoseo/MWM. A masked autoencoder with a convolutional stem learns
    visual features; a DreamerV2 world model learns dynamics on its frozen features; an
    actor-critic learns in imagination.

    One timestep is one policy step, i.e. ``action_repeat`` (2) env steps: ``learn(1_000_000)``
    on Meta-World is the paper's 2M-frame budget. Schedule: uniform random actions for
    ``learning_starts`` steps, then ``ae_init_updates`` AE-only updates (with the lr warm-up), then
    every ``train_freq`` steps one AE, one world-model and one actor-critic update (``gradient_steps``
    times).

    :param policy: ``"MWMPolicy"`` (default) or a policy class; or the env, given first:
        ``MWM("MetaWorldPush-v2")``.
    :param env: the env (a Gymnasium id, env or VecEnv) with 64x64x3 uint8 frames and Box actions.
    :param preset: ``"metaworld"``, ``"dmc"``, ``"rlbench"`` or ``"tiny"``; by default chosen from the env id.
    :param buffer_size: replay capacity in policy steps (default 2M).
    :param learning_starts: random-action policy steps before learning (default 5 000).
    :param batch_size: world-model batch in sequences (50 Meta-World, 16 DMC), each ``batch_length`` long.
    :param train_freq: policy steps between training iterations (default 5).
    :param gradient_steps: training iterations each time.
    :param replay_storage: ``"memory"``, ``"disk"`` (np.memmap), ``"auto"`` (memory if it fits in half
        the free memory, else disk) or ``"device"`` (GPU-resident: sampling gathers on the GPU).
    :param replay_dir: folder of disk replay storage (a temporary one by default).
    :param image_key: the image entry when observations are a Dict.
    :param log_update_time: log each component's update time; it synchronises a GPU around each update,
        so the default (``None``) logs times on CPU only.
    :param tune_malloc: on CPU, keep freed memory in the process (``tune_cpu_malloc``): about 2x faster
        updates on glibc, at the cost of holding the peak memory.
    :param log_images_every: every this many training iterations, log the AE reconstruction grid and the
        world model's open-loop prediction video to the logger's image-capable outputs (0: never).
    :param stats_window_size: episodes averaged in the rollout statistics.
    :param tensorboard_log: TensorBoard log folder.
    :param policy_kwargs: extra arguments of the policy class.
    :param verbose: 0 silent, 1 info, 2 debug.
    :param seed: random seed.
    :param device: ``"auto"`` (CUDA when present), ``"cpu"``, ``"cuda"``...
    :param autoencoder_from: path of a saved MWM model whose autoencoder this one starts from (frozen with
        ``freeze_autoencoder=True``).
    :param config_overrides: any :class:`~sb3_mwm.common.config.MWMConfig` field, e.g. ``mask_ratio=0.5``.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MWMPolicy": MWMPolicy}
    default_policy: ClassVar[str] = "MWMPolicy"
    policy: MWMPolicy

    def __init__(self, policy: Any = None, env: Any = None, autoencoder_from: str | None = None, **kwargs: Any):
        self.ae_initialized = False
        self.n_ae_updates = 0
        super().__init__(policy, env, **kwargs)
        if autoencoder_from is not None:
            self.transfer_autoencoder(autoencoder_from)

    def transfer_autoencoder(self, path: str) -> None:
        """Start from the autoencoder of another saved MWM model (e.g. trained on another task, appendix L).

        With ``freeze_autoencoder=True`` it is then never updated; otherwise it keeps training, and its
        initialisation phase is skipped since it is already trained.
        """
        import pathlib

        from stable_baselines3.common.save_util import load_from_zip_file

        file = pathlib.Path(path if str(path).endswith(".zip") else f"{path}.zip")
        if not file.exists():
            raise FileNotFoundError(f"No saved model at {file} to take the autoencoder from")
        _, params, _ = load_from_zip_file(file, device=self.device, print_system_info=False)
        self.policy.transfer_autoencoder(params["policy"])
        self.ae_initialized = True

    def _autoencoder_update(self, timings: dict[str, float]) -> dict[str, torch.Tensor]:
        frames, reward = self.replay_buffer.sample_frames(self.config.ae_batch_size, self.config.ae_window)
        batch = self._to_device({"frames": frames, "reward": reward})
        metrics = self._timed("ae", timings, self.policy.autoencoder_update, batch["frames"], batch["reward"])
        self.n_ae_updates += 1
        return metrics

    def _before_training(self) -> None:
        self._initialise_autoencoder()
        super()._before_training()

    def _initialise_autoencoder(self) -> None:
        if self.ae_initialized or self.config.freeze_autoencoder:
            return
        updates = self.config.ae_init_updates
        if self.verbose:
            print(f"Initialising the autoencoder with {updates} updates (lr warm-up over {self.config.ae_warmup})")
        self._repeat_updates(self._autoencoder_update, updates, "init", progress="ae_loss")
        self.ae_initialized = True

    def log_images(self) -> None:
        """Also log the autoencoder's input / masked input / reconstruction grid."""
        from stable_baselines3.common.logger import Image

        from sb3_mwm.common.visuals import reconstruction_grid

        if self.config.wm_input != "cls":  # a CLS-only world model predicts no patch tokens to decode
            super().log_images()
        frames, _ = self.replay_buffer.sample_frames(8)
        grid = reconstruction_grid(self.policy.autoencoder, self._to_device({"frames": frames})["frames"]).cpu()
        self.logger.record("images/reconstruction", Image(grid, "CHW"), exclude=("stdout", "log", "json", "csv"))

    def _train_iteration(self, timings: dict[str, float]) -> dict[str, torch.Tensor]:
        metrics = {} if self.config.freeze_autoencoder else self._autoencoder_update(timings)
        metrics.update(self._model_and_behavior_update(timings))
        return metrics
