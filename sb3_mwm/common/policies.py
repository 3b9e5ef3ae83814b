"""The policy base shared by MWM and DreamerV2: every network, the four optimisers, recurrent acting."""

from __future__ import annotations

import contextlib

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy

from sb3_mwm.common.behavior import ActorCritic
from sb3_mwm.common.config import MWMConfig
from sb3_mwm.common.optim import ModuleOptimizer, raise_if_not_finite
from sb3_mwm.common.precision import AMP_CHOICES, resolve_amp
from sb3_mwm.common.rssm import State, flatten_state
from sb3_mwm.common.world_model import WorldModel

# Autocast dtypes of a resolved ``config.amp`` (fp16 also scales each loss with a GradScaler; "auto"
# resolves to "bf16" or "none" per device, see :func:`~sb3_mwm.common.precision.resolve_amp`).
AMP_DTYPES = {"none": None, "bf16": torch.bfloat16, "fp16": torch.float16}
# ``torch.compile`` modes of ``config.compile_mode``.
COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")

# What ``predict`` carries between calls, per env: (deter (n, deter), stoch (n, S*K), prev_action (n, A)).
RecurrentState = tuple[np.ndarray, np.ndarray, np.ndarray]


class DreamerPolicy(BasePolicy):
    """Holds the world model, actor, critic and target critic, and their optimisers.

    Subclasses build the world model (:meth:`build_world_model`) and say what it encodes
    (:meth:`model_inputs`). Frames arrive channel-first as uint8 and are normalised on the device.

    :param observation_space: a (3, 64, 64) uint8 Box, or a Dict holding one under ``image_key``.
    :param action_space: a Box; actions are produced in [-1, 1] and rescaled to its bounds.
    :param lr_schedule: unused (each optimiser has its own rate in ``config``); SB3 passes it.
    :param config: every hyperparameter.
    :param image_key: the image entry of a Dict observation space.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule=None,
        config: MWMConfig | None = None,
        image_key: str | None = None,
    ):
        super().__init__(observation_space, action_space, squash_output=True)
        self.config = config if config is not None else MWMConfig()
        self.image_key = image_key
        if self.config.amp not in AMP_CHOICES:
            raise ValueError(f"amp must be one of {AMP_CHOICES}, got {self.config.amp!r}")
        self._amp: tuple[torch.device, str] | None = None  # (device, resolved amp), set on first use
        if self.config.compile_mode not in COMPILE_MODES:
            raise ValueError(f"compile_mode must be one of {COMPILE_MODES}, got {self.config.compile_mode!r}")
        self.action_dim = int(np.prod(action_space.shape))
        self.world_model = self.build_world_model()
        self.actor_critic = ActorCritic(self.world_model.rssm.feature_size, self.action_dim, self.config)
        self.build_optimizers()
        if self.config.compile:
            self.compile_networks()

    def compile_networks(self) -> None:
        """``torch.compile`` every network in place (state-dict keys unchanged, so saving is unaffected).

        Compilation happens lazily at the first call; a module that fails to compile runs eagerly.
        """
        import torch._dynamo

        from sb3_mwm.common.layers import MLP, ViT
        from sb3_mwm.common.rssm import LayerNormGRUCell

        torch._dynamo.config.suppress_errors = True  # fall back to eager instead of failing the update
        # Dynamo cannot trace StepwiseLinear's backward-time bookkeeping: the compiled GRU runs its own layer.
        self.world_model.rssm.deferred_weight_grads = False
        hot = (ViT, MLP, LayerNormGRUCell, *self.compiled_module_types())
        for module in self.modules():
            if isinstance(module, hot):
                module.compile(dynamic=False, mode=self.config.compile_mode)

    def compiled_module_types(self) -> tuple[type, ...]:
        """Further module types that :meth:`compile_networks` compiles (subclasses add their stems)."""
        return ()

    # --- construction (subclasses extend) ---
    def build_world_model(self) -> WorldModel:
        """The world model; subclasses choose its encoder and decoder."""
        raise NotImplementedError

    def build_optimizers(self) -> None:
        """The world-model, actor and critic optimisers."""
        config = self.config
        common = {
            "eps": config.adam_eps,
            "eps_hat": config.adam_eps_hat,
            "clip": config.grad_clip,
            "grad_scaling": config.amp == "fp16",
        }
        common["decay_all"] = not config.decay_kernels_only
        self.model_optimizer = ModuleOptimizer(
            "model", [self.world_model], config.model_lr, weight_decay=config.model_weight_decay, **common
        )
        self.actor_optimizer = ModuleOptimizer(
            "actor", [self.actor_critic.actor], config.actor_lr, weight_decay=config.ac_weight_decay, **common
        )
        self.critic_optimizer = ModuleOptimizer(
            "critic",
            [self.actor_critic.critic],
            config.critic_lr,
            weight_decay=config.ac_weight_decay,
            **common,
        )

    def optimizer_names(self) -> list[str]:
        """Attribute names of the optimisers (saved by the algorithm)."""
        return ["model_optimizer", "actor_optimizer", "critic_optimizer"]

    def check_finite(self) -> None:
        """Raise ``NonFiniteLossError`` for the first non-finite update since the last check (one sync)."""
        raise_if_not_finite([opt for name in self.optimizer_names() if (opt := getattr(self, name)) is not None])

    def _get_constructor_parameters(self) -> dict:
        data = super()._get_constructor_parameters()
        data.update(config=self.config, image_key=self.image_key)
        return data

    # --- helpers ---
    @property
    def amp(self) -> str:
        """``config.amp`` as this device runs it: ``"auto"`` resolved to ``"bf16"`` or ``"none"``."""
        if self._amp is None or self._amp[0] != self.device:
            self._amp = (self.device, resolve_amp(self.config.amp, self.device))
        return self._amp[1]

    def autocast(self):
        """Autocast to the resolved :attr:`amp`'s dtype (bf16 / fp16), or nothing for fp32."""
        dtype = AMP_DTYPES[self.amp]
        if dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=dtype)

    def model_inputs(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, T, C, H, W) uint8 frames -> (world-model inputs, reconstruction targets), detached.

        Under amp they may be in the autocast dtype (MWM's AE features).
        """
        raise NotImplementedError

    def embed_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, T, C, H, W) uint8 frames -> (B, T, E) RSSM embeddings (no gradient)."""
        with torch.no_grad():
            return self.world_model.encoder(self.model_inputs(frames)[0].float())

    def decode_pixels(self, feature: torch.Tensor) -> torch.Tensor:
        """(..., F) RSSM features -> (..., C, H, W) predicted frames in [0, 1] (for visualisation)."""
        raise NotImplementedError

    @torch.no_grad()
    def open_loop(self, batch: dict[str, torch.Tensor], context: int = 5) -> dict[str, torch.Tensor]:
        """The world model's open-loop predictions (paper appendix E.2, Figure 7).

        The first ``context`` frames of each (B, T) sequence are observed (posterior); the rest are
        imagined with the replayed actions (prior). Returns (B, T, C, H, W) ``true`` and ``predicted``
        frames in [0, 1].
        """
        frames = batch["observation"]
        embed = self.embed_frames(frames[:, :context])
        rssm = self.world_model.rssm
        post, _ = rssm.observe(embed, batch["action"][:, :context], batch["is_first"][:, :context])
        features = [rssm.feature(post)]
        if frames.shape[1] > context:
            last = {key: value[:, -1] for key, value in post.items()}
            prior = rssm.imagine(batch["action"][:, context:], last)
            features.append(rssm.feature(prior))
        predicted = self.decode_pixels(torch.cat(features, 1))
        return {"true": frames.float() / 255.0, "predicted": predicted}

    # --- updates (each returns detached scalar metrics on the device; none synchronises with the host) ---
    def world_model_update(self, batch: dict[str, torch.Tensor]) -> tuple[State, dict[str, torch.Tensor]]:
        """One world-model step on a (B, T) batch -> (detached posterior states, metrics)."""
        inputs, target = self.model_inputs(batch["observation"])
        with self.autocast():
            loss, post, metrics = self.world_model.loss(
                inputs, target, batch["action"], batch["reward"], batch["is_first"], batch["is_terminal"]
            )
        metrics.update(self.model_optimizer.step(loss))
        return {key: value.detach() for key, value in post.items()}, metrics

    def behavior_update(self, post: State, is_terminal: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """One actor and one critic step from every posterior state of the world-model batch."""
        start = flatten_state(post)  # (B*T, ...) start states, already detached
        terminal = is_terminal.flatten() if is_terminal is not None else None
        with self.autocast():
            actor_loss, critic_loss, metrics = self.actor_critic.losses(self.world_model, start, terminal)
        metrics.update(self.actor_optimizer.step(actor_loss))
        metrics.update(self.critic_optimizer.step(critic_loss))
        self.actor_critic.update_target()
        return metrics

    # --- acting ---
    def initial_state(self, n_envs: int) -> RecurrentState:
        """Zero recurrent state for ``n_envs`` envs."""
        rssm = self.world_model.rssm
        return (
            np.zeros((n_envs, rssm.deter), np.float32),
            np.zeros((n_envs, rssm.stoch * rssm.classes), np.float32),
            np.zeros((n_envs, self.action_dim), np.float32),
        )

    @torch.no_grad()
    def act(
        self,
        frames: torch.Tensor,
        state: RecurrentState,
        is_first: np.ndarray,
        deterministic: bool,
        sample_posterior: bool | None = None,
    ) -> tuple[np.ndarray, RecurrentState]:
        """One filtering step and an action in [-1, 1] for (n, C, H, W) uint8 frames.

        ``sample_posterior`` (deterministic actions only; ``None``: ``not config.eval_state_mean``) samples
        the RSSM posterior, as the authors' evaluation does, instead of taking its mode.
        """
        deter, stoch, prev_action = (torch.as_tensor(x, device=self.device) for x in state)
        first = torch.as_tensor(np.asarray(is_first, np.float32), device=self.device)
        embed = self.embed_frames(frames[:, None])[:, 0]  # (n, E)
        rssm = self.world_model.rssm
        # Training samples the posterior. Deterministic actions take its mode by default, so that they repeat;
        # the authors' evaluation samples it (sample_posterior=True, what the benchmark runner uses).
        if not deterministic:
            sample = True
        elif sample_posterior is None:
            sample = not self.config.eval_state_mean
        else:
            sample = bool(sample_posterior)
        post, _ = rssm.obs_step(
            {"deter": deter, "stoch": stoch, "logits": stoch.view(-1, rssm.stoch, rssm.classes)},
            prev_action,
            embed,
            first,
            sample=sample,
        )
        policy = self.actor_critic.actor(rssm.feature(post))
        action = policy.mode() if deterministic else policy.rsample()
        new_state = (post["deter"].cpu().numpy(), post["stoch"].cpu().numpy(), action.cpu().numpy())
        return new_state[2].copy(), new_state

    def frames_from_obs(self, observation) -> tuple[torch.Tensor, bool]:
        """SB3 observations (HWC or CHW, one or batched, Dict or Box) -> ((n, C, H, W) uint8, vectorized)."""
        image = observation[self.image_key] if isinstance(observation, dict) and self.image_key else observation
        dtype = getattr(image, "dtype", None)
        if dtype is not None and dtype not in (np.uint8, torch.uint8):
            raise ValueError(
                f"expected uint8 frames in [0, 255] of shape 64x64x3 (or 3x64x64), got dtype {dtype}: "
                "pass the env's frames as they are; float frames in [0, 1] need (frames * 255).astype(np.uint8)"
            )
        tensor, vectorized = self.obs_to_tensor(observation)
        if isinstance(tensor, dict):
            tensor = tensor[self.image_key]
        return tensor, vectorized

    def predict(
        self,
        observation,
        state: RecurrentState | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
        sample_posterior: bool | None = None,
    ) -> tuple[np.ndarray, RecurrentState]:
        """Actions for observations, carrying the RSSM state like sb3-contrib's RecurrentPPO.

        ``state`` is ``(deter, stoch, prev_action)`` per env (``None`` starts fresh); envs whose
        ``episode_start`` is set restart from the zero state. ``deterministic=True`` takes the actor's mode
        and the posterior's mode (with the config's default ``eval_state_mean=True``), so the same model,
        observations, state and ``episode_start`` give the same actions in any process.
        ``sample_posterior=True`` is the authors' evaluation protocol instead: the posterior sampled, the
        actor's mode (seed torch to repeat it).
        """
        self.set_training_mode(False)
        frames, vectorized = self.frames_from_obs(observation)
        n_envs = frames.shape[0]
        if state is None:
            state = self.initial_state(n_envs)
            episode_start = np.ones(n_envs, bool)
        if episode_start is None:
            episode_start = np.zeros(n_envs, bool)
        start = np.asarray(episode_start).reshape(n_envs)
        actions, state = self.act(frames, state, start, deterministic, sample_posterior)
        actions = self.unscale_action(actions.reshape((-1, *self.action_space.shape)))
        actions = np.clip(actions, self.action_space.low, self.action_space.high)
        if not vectorized:
            actions = actions.squeeze(0)
        return actions, state

    def _predict(self, observation: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        """Stateless prediction (a fresh RSSM state): prefer :meth:`predict`, which carries the state."""
        frames = observation[self.image_key] if isinstance(observation, dict) else observation
        actions, _ = self.act(frames, self.initial_state(frames.shape[0]), np.ones(frames.shape[0]), deterministic)
        return torch.as_tensor(actions, device=self.device)

    def forward(self, observation: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        return self._predict(observation, deterministic)
