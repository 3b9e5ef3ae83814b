"""What a world model can learn from a representation, on a fixed replay (``benchmarks/representation_probe.py``).

A run mixes three things that move together: the data the policy collects, MWM's autoencoder (AE) and
the world model reading the AE's tokens. The probe holds the data fixed: :func:`build_probe_replay`
records a task's random-action prefill plus episodes of Meta-World's scripted policy at a few
action-noise levels (so that rewards cover their range and successes occur), and a held-out set of the
same kinds, once per seed, cached outside the work tree. :func:`run_probe` then trains, on that
replay,

1. MWM's AE alone for a budget of updates, measuring how much its tokens vary from frame to frame
   (:func:`token_statistics`: what the world model's feature term can gain from knowing the frame) and
   how far they still move (:func:`token_drift`: the world model's moving target);
2. a fresh world model for a fixed number of updates on those tokens, with the AE frozen or still
   training beside it (as in a run), logging its KL a step and the feature loss split into the part a
   frame-independent prediction could remove and the part only the latent can (:func:`loss_split`);
   then the world model's reward R² while filtering and open loop on the held-out episodes
   (:func:`~sb3_mwm.diagnostics.world_model_diagnostics`);
3. DreamerV2's world model on the same replay and number of updates, the control.

No actor-critic update runs: the actor's gradients never reach the world model, so the world model
learns the same without them. Letters: M frames, N tokens, D channels, E embedding, B batch, T steps.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import os
import pathlib
import shutil
import time
from collections import defaultdict

import numpy as np
import torch
from gymnasium import spaces

from sb3_mwm.benchmarking.specs import algorithm_policy
from sb3_mwm.common.buffers import SequenceReplayBuffer, saved_replay_meta
from sb3_mwm.diagnostics import _r2, replay_episodes, spread_indices, world_model_diagnostics

BF16_EPS = 2.0**-8
"""bf16's relative rounding step (8 bits of mantissa): the spacing of representable values near 1."""
OBSERVATION_SPACE = spaces.Box(0, 255, (3, 64, 64), np.uint8)
ACTION_SPACE = spaces.Box(-1.0, 1.0, (4,), np.float32)
OPEN_LOOP_STEPS = (1, 5, 15)
"""Imagined steps at which the open-loop reward R² is reported."""


def default_cache() -> pathlib.Path:
    """``$SB3_MWM_CACHE`` or ``$XDG_CACHE_HOME/sb3_mwm`` (``~/.cache/sb3_mwm``): replays kept between runs."""
    if os.environ.get("SB3_MWM_CACHE"):
        return pathlib.Path(os.environ["SB3_MWM_CACHE"])
    return pathlib.Path(os.environ.get("XDG_CACHE_HOME", pathlib.Path.home() / ".cache")) / "sb3_mwm"


@dataclasses.dataclass(frozen=True)
class ProbeReplaySpec:
    """The episodes of a probe replay; equal specs give identical replays (every draw comes from ``seed``)."""

    task: str
    """Meta-World task, e.g. ``"door-lock"``."""
    seed: int = 0
    random_steps: int = 5000
    """Policy steps of uniform random actions (the runs' prefill), in whole episodes."""
    noise_levels: tuple[float, ...] = (0.1, 0.3, 0.6, 1.0)
    """Std of the Gaussian noise added to the scripted policy's actions (then clipped to [-1, 1])."""
    episodes_per_level: int = 5
    heldout_per_level: int = 2
    """Held-out episodes of the scripted policy at each noise level (never trained on)."""
    heldout_random: int = 2
    """Held-out episodes of random actions."""
    heldout_seed: int | None = None
    """Draw the held-out episodes from their own stream with this seed, so that replays differing only in
    their trained-on episodes share them; ``None``: drawn after the trained-on ones, from ``seed``'s stream."""
    episode_length: int = 250
    fast_render: bool = True
    """The comparison's rendering (``fast_render``)."""

    def __post_init__(self):
        counts = (self.random_steps, self.episodes_per_level, self.heldout_per_level, self.heldout_random)
        if min(counts) < 0 or self.episode_length < 1:
            raise ValueError(f"episode counts and steps must be >= 0 and episode_length >= 1, got {self}")
        if any(not 0 <= level for level in self.noise_levels):
            raise ValueError(f"noise levels must be >= 0, got {self.noise_levels}")
        if self.random_steps < self.episode_length and self.episodes_per_level * len(self.noise_levels) == 0:
            raise ValueError("the replay would hold no training episode")

    def key(self) -> str:
        """The cache folder's name: task, seed and a hash of every field that is not ``None`` (so an optional
        field left unset keeps the keys of the replays recorded without it)."""
        fields = {name: value for name, value in dataclasses.asdict(self).items() if value is not None}
        digest = hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:10]
        return f"{self.task}_seed{self.seed}_{digest}"


def scripted_policy(task: str):
    """Meta-World's scripted policy for ``task`` (``metaworld.policies``), acting on the 39-d state."""
    import metaworld.policies

    from sb3_mwm.envs.metaworld import task_to_camel

    name = f"Sawyer{task_to_camel(task)}V3Policy"
    if not hasattr(metaworld.policies, name):
        raise ValueError(f"Meta-World has no scripted policy {name} for the task {task!r}")
    return getattr(metaworld.policies, name)()


def _record_episodes(env, plan: list[float | None], rng: np.random.Generator, buffer, policy) -> list[dict]:
    """One episode per entry of ``plan`` (``None``: random actions; a number: the scripted policy with that
    noise) into ``buffer``; returns each one's kind, return and success."""
    stats = []
    for noise in plan:
        obs, info = env.reset(seed=int(rng.integers(1 << 30)))
        done, total, success = False, 0.0, False
        while not done:
            if noise is None:
                action = rng.uniform(-1, 1, 4)
            else:
                action = policy.get_action(info["state"]) + rng.normal(0.0, noise, 4)
            action = np.clip(action, -1, 1).astype(np.float32)
            next_obs, reward, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            buffer.add(
                obs.transpose(2, 0, 1)[None],
                next_obs.transpose(2, 0, 1)[None],
                action[None],
                np.array([reward]),
                np.array([done]),
                [{"TimeLimit.truncated": truncated}],
            )
            obs, total, success = next_obs, total + reward, success or info["success"]
        stats.append({"noise": noise, "return": float(total), "success": bool(success)})
    return stats


def build_probe_replay(spec: ProbeReplaySpec, cache: str | os.PathLike | None = None, verbose: bool = True):
    """The folder of ``spec``'s replay (``train/`` and ``heldout/``, saved replays, and ``episodes.json``),
    recorded on first use and read from ``cache`` (:func:`default_cache` ``/probe_replays``) after that."""
    import gymnasium as gym

    from sb3_mwm.envs import metaworld_env_id

    folder = pathlib.Path(cache or default_cache() / "probe_replays") / spec.key()
    if (folder / "episodes.json").exists():
        return folder
    policy = scripted_policy(spec.task)
    env = gym.make(metaworld_env_id(spec.task), episode_length=spec.episode_length, fast_render=spec.fast_render)
    rng = np.random.default_rng(spec.seed)
    random_episodes = -(-spec.random_steps // spec.episode_length)  # whole episodes
    plans = {
        "train": [None] * random_episodes
        + [level for level in spec.noise_levels for _ in range(spec.episodes_per_level)],
        "heldout": [None] * spec.heldout_random
        + [level for level in spec.noise_levels for _ in range(spec.heldout_per_level)],
    }
    partial = folder.with_name(folder.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    episodes, start = {}, time.perf_counter()
    try:
        for part, plan in plans.items():
            buffer = SequenceReplayBuffer(
                len(plan) * (spec.episode_length + 1) + 1, OBSERVATION_SPACE, ACTION_SPACE, storage="memory"
            )
            if part == "heldout" and spec.heldout_seed is not None:
                rng = np.random.default_rng(spec.heldout_seed)
            episodes[part] = _record_episodes(env, plan, rng, buffer, policy)
            buffer.save(partial / part)
            if verbose:
                returns = [e["return"] for e in episodes[part]]
                print(
                    f"probe replay {spec.task} {part}: {len(plan)} episodes, returns {min(returns):.0f}-"
                    f"{max(returns):.0f}, {sum(e['success'] for e in episodes[part])} successes "
                    f"({time.perf_counter() - start:.0f} s)"
                )
    finally:
        env.close()
    (partial / "episodes.json").write_text(json.dumps({"spec": dataclasses.asdict(spec), **episodes}, indent=1))
    if folder.exists():  # another process recorded it meanwhile: same spec, same replay
        shutil.rmtree(partial)
    else:
        partial.rename(folder)
    return folder


# --- measures ---
def token_statistics(tokens: torch.Tensor) -> dict[str, float]:
    """(M, N, D) tokens of M frames -> ``frame_variance`` (each channel's variance across the frames,
    summed over channels, averaged over tokens: what a squared-error loss summed over channels can gain
    from knowing the frame) and ``mean_square`` (the same sum of the tokens' squares)."""
    values = tokens.double()
    return {
        "frame_variance": float(values.var(0, unbiased=False).sum(-1).mean()),
        "mean_square": float((values**2).mean(0).sum(-1).mean()),
    }


def token_drift(before: torch.Tensor, after: torch.Tensor) -> float:
    """How far (M, N, D) tokens of the same frames moved: squared distance summed over channels,
    averaged over tokens and frames (in the units of :func:`token_statistics`)."""
    return float(((after.double() - before.double()) ** 2).sum(-1).mean())


def loss_split(prediction: torch.Tensor, target: torch.Tensor, scale: float) -> dict[str, float]:
    """A squared-error loss of (M, ...) predictions of M frames' targets, split in two.

    The loss a frame is ``scale`` times the squared error summed over the target's elements (MWM: 1 / N,
    summed over channels, averaged over tokens; DreamerV2: 0.5, summed over pixels). Its mean over the
    frames is exactly ``mean_error`` + ``residual``: ``mean_error``, the error of the mean prediction
    against the mean target, is what a frame-independent prediction could remove; ``residual`` is the
    error of the frame-dependent parts, which only a latent that knows the frame can remove.
    ``target_variance`` is the residual of a constant prediction (its ceiling) and ``explained``
    = 1 - residual / target_variance the share of the frame-dependent variance the model predicts.
    """
    prediction, target = prediction.double().flatten(1), target.double().flatten(1)
    mean_prediction, mean_target = prediction.mean(0), target.mean(0)
    mean_error = scale * float(((mean_prediction - mean_target) ** 2).sum())
    residual = scale * float((((prediction - mean_prediction) - (target - mean_target)) ** 2).sum(1).mean())
    variance = scale * float(((target - mean_target) ** 2).sum(1).mean())
    return {
        "loss": mean_error + residual,
        "mean_error": mean_error,
        "residual": residual,
        "target_variance": variance,
        "explained": 1.0 - residual / variance if variance > 0 else float("nan"),
    }


def embedding_spread(embed: torch.Tensor) -> dict[str, float]:
    """(M, E) world-model embeddings of M frames -> their spread across frames (std, averaged over E), and
    that spread in units of bf16's rounding step at the embedding's magnitude (``bf16_steps``: below ~1
    the frames' differences are lost to rounding under bf16)."""
    values = embed.double()
    spread = float(values.std(0, unbiased=False).mean())
    magnitude = float(values.abs().mean())
    return {"spread": spread, "bf16_steps": spread / (magnitude * BF16_EPS) if magnitude > 0 else float("nan")}


RIDGES = (1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0)
"""Ridge strengths :func:`linear_readout` chooses from (per sample, on standardised features)."""


def _ridge(x: np.ndarray, y: np.ndarray, ridge: float) -> tuple[np.ndarray, float]:
    gram = x.T @ x + ridge * len(x) * np.eye(x.shape[1])
    weights = np.linalg.solve(gram, x.T @ (y - y.mean()))
    return weights, float(y.mean())


def linear_readout(
    train: list[tuple[np.ndarray, np.ndarray]], test: list[tuple[np.ndarray, np.ndarray]]
) -> dict[str, float]:
    """How much of the reward a linear map can read from a representation, on episodes it was not fit on.

    ``train`` and ``test`` are per-episode ``((T, F) features, (T,) reward)`` pairs. A ridge regression on
    features standardised with the training episodes' statistics, fit with every fourth training episode
    (at least one) held back to choose its strength from :data:`RIDGES`, refit on all of them and scored on ``test``:
    ``r2`` (held out) and ``r2_train`` (in sample). Where the representation carries the reward in a form
    that holds across episodes, ``r2`` is high even when a learned reward head overfits; where it does not,
    no head on top of it can generalise.
    """
    if len(train) < 2 or not test:
        raise ValueError(f"a linear readout needs at least 2 training episodes and 1 test episode, got {len(train)}")

    x = np.concatenate([f for f, _ in train]).astype(np.float64)
    mean, std = x.mean(0), x.std(0) + 1e-6

    def stack(pairs):  # standardised features and rewards of these episodes
        return np.concatenate([(f - mean) / std for f, _ in pairs]), np.concatenate([r for _, r in pairs])

    held = np.arange(len(train)) % 4 == min(3, len(train) - 1)  # every fourth, at least one
    fit_x, fit_y = stack([pair for pair, h in zip(train, held) if not h])
    val_x, val_y = stack([pair for pair, h in zip(train, held) if h])
    scores = {}
    for ridge in RIDGES:
        weights, bias = _ridge(fit_x, fit_y, ridge)
        scores[ridge] = _r2(val_x @ weights + bias, val_y)
    best = max(scores, key=lambda k: -np.inf if np.isnan(scores[k]) else scores[k])
    x, y = stack(train)
    weights, bias = _ridge(x, y, best)
    test_x, test_y = stack(test)
    return {"r2": _r2(test_x @ weights + bias, test_y), "r2_train": _r2(x @ weights + bias, y), "ridge": best}


# --- the probe ---
def _frames(episodes: list[dict], count: int) -> torch.Tensor:
    """``count`` frames spread evenly over ``episodes``: (M, C, H, W) uint8."""
    stacked = np.concatenate([e["observation"] for e in episodes])
    return torch.as_tensor(stacked[spread_indices(len(stacked), count)])


def _windows(episodes: list[dict], count: int, length: int) -> dict[str, torch.Tensor]:
    """``count`` (B, T) windows of ``length`` steps spread over ``episodes``, as a world-model batch."""
    picks = [(i, start) for i, e in enumerate(episodes) for start in range(0, len(e["reward"]) - length + 1, length)]
    if not picks:
        raise ValueError(f"the held-out episodes are shorter than a world-model window ({length} steps)")
    chosen = [picks[i] for i in spread_indices(len(picks), count)]
    batch = {
        name: torch.as_tensor(np.stack([episodes[i][name][s : s + length] for i, s in chosen]))
        for name in ("observation", "action", "reward")
    }
    batch["action"], batch["reward"] = batch["action"].float(), batch["reward"].float()
    batch["is_first"] = torch.zeros(len(chosen), length)
    batch["is_first"][:, 0] = 1
    batch["is_terminal"] = torch.zeros(len(chosen), length)
    return batch


class _Probe:
    """One policy, its replay and the held-out data it is measured on."""

    def __init__(
        self,
        policy,
        replay: SequenceReplayBuffer,
        heldout: list[dict],
        trained: list[dict],
        eval_frames: int,
        seed: int,
    ):
        self.policy, self.replay, self.heldout, self.trained = policy, replay, heldout, trained
        config = policy.config
        self.frames = _frames(heldout, eval_frames)  # (M, C, H, W)
        self.windows = _windows(heldout, max(eval_frames // config.batch_length, 1), config.batch_length)
        self.scale = 1.0 / self.windows_target_tokens() if self.is_mwm else 0.5
        self.seed = seed

    @property
    def is_mwm(self) -> bool:
        return hasattr(self.policy, "autoencoder")

    def windows_target_tokens(self) -> int:
        return 1 + self.policy.config.grid**2 if self.policy.config.wm_input == "all" else 1

    @torch.no_grad()
    def tokens(self) -> torch.Tensor:
        """The AE's z^{c,0} of the held-out frames, as the world model reads them: (M, N, D)."""
        with self.policy.autocast():
            return torch.cat([self.policy.autoencoder.features(chunk) for chunk in self.frames.split(256)]).float()

    def ae_update(self) -> dict[str, torch.Tensor]:
        config = self.policy.config
        frames, reward = self.replay.sample_frames(config.ae_batch_size, config.ae_window)
        return self.policy.autoencoder_update(torch.from_numpy(frames), torch.from_numpy(reward))

    def wm_update(self) -> dict[str, torch.Tensor]:
        config = self.policy.config
        sample = self.replay.sample(config.batch_size, config.batch_length)._asdict()
        batch = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in sample.items()}
        batch = {k: v.float() if v.dtype == torch.bool else v for k, v in batch.items()}
        return self.policy.world_model_update(batch)[1]

    @torch.no_grad()
    def split(self) -> dict[str, float]:
        """:func:`loss_split` of the decoder's filtering predictions on the held-out windows, and the
        embeddings' spread across their frames."""
        policy, batch = self.policy, self.windows
        world_model = policy.world_model
        inputs, target = policy.model_inputs(batch["observation"])
        with torch.random.fork_rng(), policy.autocast():  # the same posterior samples at every measurement
            torch.manual_seed(self.seed)
            embed = world_model.encoder(inputs)  # (B, T, E)
            post, _ = world_model.rssm.observe(embed, batch["action"], batch["is_first"])
            prediction = world_model.decoder(world_model.rssm.feature(post))
        out = loss_split(prediction.flatten(0, 1).float(), target.flatten(0, 1).float(), self.scale)
        out.update({f"embedding_{k}": v for k, v in embedding_spread(embed.flatten(0, 1).float()).items()})
        return out

    def diagnostics(self) -> dict:
        """World-model fit on the held-out episodes: KL, reward R² filtering and open loop, target explained;
        the reward R² while filtering on as many of the trained-on episodes (``reward_r2_trained``: far
        above the held-out one, the reward head learned those episodes rather than the task); MWM's AE
        reward head on held-out single frames (``ae_reward_r2``); and :func:`linear_readout`'s held-out R²
        of the reward from the world model's embedding of a frame (``readout_r2_embedding``) and from its
        posterior feature (``readout_r2_latent``), fit on the trained-on episodes."""
        self.policy.set_training_mode(False)
        options = {"context": 5, "horizon": 15, "stride": 10, "seed": self.seed, "keep_features": True}
        result = world_model_diagnostics(self.policy, self.heldout, **options)
        trained = world_model_diagnostics(self.policy, self.trained, **options)
        self.policy.set_training_mode(True)
        filtering, loop = result["filtering"], result["open_loop"]
        readout = {}
        for name in ("embedding", "latent"):
            pairs = [list(zip(run["features"][name], run["features"]["reward"])) for run in (trained, result)]
            fit = linear_readout(*pairs)
            readout.update({f"readout_r2_{name}": fit["r2"], f"readout_r2_{name}_trained": fit["r2_train"]})
        ae = result["autoencoder"] or {}
        return {
            "kl": filtering["kl"],
            "reward_r2": filtering["reward_r2"],
            "reward_r2_symlog": filtering["reward_r2_symlog"],
            "reward_r2_trained": trained["filtering"]["reward_r2"],
            **{f"reward_r2_open_loop_{h}": loop["reward_r2"][h - 1] for h in OPEN_LOOP_STEPS},
            "target_explained": filtering["target_explained"],
            "target_explained_open_loop_5": loop["target_explained"][4],
            "ae_reward_r2": ae.get("reward_r2_unmasked"),
            "ae_reward_r2_masked": ae.get("reward_r2_masked"),
            **readout,
            "windows": result["windows"],
        }


def _means(collected: dict[str, list[torch.Tensor]]) -> dict[str, float]:
    return {key: float(torch.stack(values).float().mean()) for key, values in collected.items()}


def run_probe(
    replay_folder: str | os.PathLike,
    algo: str = "mwm",
    preset: str = "small",
    overrides: dict | None = None,
    ae_updates: int | None = None,
    wm_updates: int = 1500,
    log_every: int = 100,
    modes: tuple[str, ...] = ("frozen", "training"),
    eval_frames: int = 512,
    seed: int = 0,
    verbose: bool = True,
) -> dict:
    """Train and measure one configuration on a probe replay (see the module docstring).

    :param replay_folder: a folder of :func:`build_probe_replay`.
    :param algo: ``"mwm"`` or ``"dreamerv2"``.
    :param preset: the config preset; ``overrides`` on top (e.g. ``{"amp": "bf16"}``).
    :param ae_updates: MWM's AE-only updates before the world model starts (default: the config's
        ``ae_init_updates``), measured every ``log_every``.
    :param wm_updates: world-model updates, measured every ``log_every``.
    :param modes: MWM's world model on the AE ``"frozen"`` after its AE-only updates and/or with the AE
        ``"training"`` on (one AE update per world-model update, as in a run), each from the same
        initial weights. DreamerV2 has one mode, ``"pixels"``.
    :param eval_frames: held-out frames the tokens and losses are measured on.
    :returns: ``{"config", "ae", "world_model": {mode: {"log", "final", "seconds"}}}``.
    """
    from sb3_mwm.common.utils import tune_cpu_malloc

    if log_every < 1 or wm_updates < 1:
        raise ValueError(f"wm_updates and log_every must be >= 1, got {wm_updates}, {log_every}")
    unknown = set(modes) - {"frozen", "training"}
    if algo == "mwm" and (unknown or not modes):
        raise ValueError(f"MWM's modes are 'frozen' and 'training', got {modes}")
    tune_cpu_malloc()
    torch.manual_seed(seed)
    policy = algorithm_policy(algo, OBSERVATION_SPACE, ACTION_SPACE, preset, overrides)
    config = policy.config
    policy.set_training_mode(True)
    folder = pathlib.Path(replay_folder)
    meta = saved_replay_meta(folder / "train")
    replay = SequenceReplayBuffer(
        meta["capacity"], OBSERVATION_SPACE, ACTION_SPACE, prioritize_ends=config.prioritize_ends, storage="memory",
        seed=seed,
    )  # fmt: skip
    replay.load(folder / "train")
    heldout = replay_episodes(folder / "heldout", count=10_000, pick="spread")
    trained = replay_episodes(folder / "train", count=len(heldout), pick="spread")  # the same number, all kinds
    probe = _Probe(policy, replay, heldout, trained, eval_frames, seed)
    result = {"config": dataclasses.asdict(config), "amp": policy.amp, "ae": None, "world_model": {}}

    def say(text: str) -> None:
        if verbose:
            print(text, flush=True)

    if probe.is_mwm:
        ae_updates = config.ae_init_updates if ae_updates is None else ae_updates
        result["ae"] = _train_autoencoder(probe, ae_updates, log_every, say)
    else:
        modes = ("pixels",)
    start_state, replay_state = copy.deepcopy(policy), copy.deepcopy(replay.rng.bit_generator.state)
    for mode in modes:  # each from the same weights, drawing the same batches and noise
        probe.policy = copy.deepcopy(start_state)
        probe.policy.set_training_mode(True)
        replay.rng.bit_generator.state = copy.deepcopy(replay_state)
        torch.manual_seed(seed + 1)
        result["world_model"][mode] = _train_world_model(probe, mode, wm_updates, log_every, say)
    return result


def _train_autoencoder(probe: _Probe, updates: int, log_every: int, say) -> dict:
    """AE-only updates, the tokens measured every ``log_every``."""
    batch = probe.policy.config.ae_batch_size
    previous = probe.tokens()
    log = [{"updates": 0, "frames_seen": 0, **token_statistics(previous), "drift_per_1000": None}]
    collected: dict[str, list[torch.Tensor]] = defaultdict(list)
    start = time.perf_counter()
    for update in range(1, updates + 1):
        for key, value in probe.ae_update().items():
            collected[key].append(value)
        if update % log_every == 0 or update == updates:
            tokens = probe.tokens()
            since = update - log[-1]["updates"]
            entry = {"updates": update, "frames_seen": update * batch, **token_statistics(tokens)}
            entry["drift_per_1000"] = token_drift(previous, tokens) * 1000 / since
            entry.update(_means(collected))
            log.append(entry)
            previous, collected = tokens, defaultdict(list)
            say(
                f"  AE {update}/{updates}: pixel loss {entry['ae_pixel_loss']:.4f}, token variance across frames "
                f"{entry['frame_variance']:.4f}, drift {entry['drift_per_1000']:.3f} per 1000 updates"
            )
    return {"log": log, "seconds": time.perf_counter() - start, "updates": updates}


def _train_world_model(probe: _Probe, mode: str, updates: int, log_every: int, say) -> dict:
    """World-model updates (with AE updates beside them in mode ``"training"``), measured every ``log_every``."""
    log = [{"updates": 0, **probe.split()}]
    previous = probe.tokens() if probe.is_mwm else None
    if previous is not None:
        log[0].update(token_statistics(previous))
    collected: dict[str, list[torch.Tensor]] = defaultdict(list)
    start, wm_seconds = time.perf_counter(), 0.0
    for update in range(1, updates + 1):
        if mode == "training":
            for key, value in probe.ae_update().items():
                collected[key].append(value)
        begin = time.perf_counter()
        for key, value in probe.wm_update().items():
            collected[key].append(value)
        wm_seconds += time.perf_counter() - begin
        if update % log_every == 0 or update == updates:
            entry = {"updates": update, **_means(collected), **probe.split()}
            if previous is not None:
                tokens = probe.tokens()
                entry.update(token_statistics(tokens))
                entry["drift_per_1000"] = token_drift(previous, tokens) * 1000 / (update - log[-1]["updates"])
                previous = tokens
            log.append(entry)
            collected = defaultdict(list)
            say(
                f"  {mode} {update}/{updates}: KL {entry['kl']:.3f}, reconstruction loss {entry['loss']:.4f} = mean "
                f"{entry['mean_error']:.4f} + frame-dependent {entry['residual']:.4f} "
                f"of {entry['target_variance']:.4f} "
                f"(explained {entry['explained']:.2f}), reward loss {entry['reward_loss']:.4f}"
            )
    return {
        "log": log,
        "final": probe.diagnostics(),
        "seconds": time.perf_counter() - start,
        "seconds_per_wm_update": wm_seconds / updates,
    }


def summarize_probe(result: dict, settle: int = 300) -> dict[str, dict[str, float]]:
    """Per mode, the numbers the probe's table shows: KL a step averaged over the logs after ``settle``
    updates, the last log's explained share of the target's frame-dependent variance, and the final
    held-out reward R² (filtering, open loop at 1 / 5 / 15 steps); for MWM also the tokens' variance
    across frames when the world model starts."""
    rows = {}
    start_variance = result["ae"]["log"][-1]["frame_variance"] if result.get("ae") else None
    for mode, run in result["world_model"].items():
        after = [entry["kl"] for entry in run["log"][1:] if entry["updates"] > settle] or [run["log"][-1]["kl"]]
        last = run["log"][-1]
        rows[mode] = {
            "token_variance_start": start_variance,
            "kl_after_settle": float(np.mean(after)),
            "kl_min_after_settle": float(np.min(after)),
            "explained": last["explained"],
            "mean_error": last["mean_error"],
            "residual": last["residual"],
            "target_variance": last["target_variance"],
            "embedding_bf16_steps": last["embedding_bf16_steps"],
            **{key: run["final"][key] for key in ("reward_r2", *(f"reward_r2_open_loop_{h}" for h in OPEN_LOOP_STEPS))},
            **{
                key: run["final"].get(key)
                for key in ("reward_r2_trained", "ae_reward_r2", "readout_r2_embedding", "readout_r2_latent")
            },
            "seconds_per_wm_update": run["seconds_per_wm_update"],
        }
    return rows
