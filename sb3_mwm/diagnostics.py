"""Where a world-model agent breaks: its world model's fit on recorded episodes.

:func:`world_model_diagnostics` reads a trained MWM or DreamerV2 policy against episodes from a replay and
measures, in the units both methods share, what the logged losses cannot compare across methods:

- **filtering** (posterior over the whole episode): the reward head's R² and correlation with the real
  reward, its R² in symlog space (the space MWM's reward loss works in, where the few large rewards weigh
  little) and its mean error on the steps of the top tenth of the real rewards (``reward_bias_top``:
  negative where the model under-predicts the rare large rewards that a task's progress brings), the
  decoder's explained variance of its own reconstruction target (MWM: the AE's tokens;
  DreamerV2: pixels), KL(posterior ‖ prior) per step, and the critic's correlation with the real return;
- **open loop** (``context`` observed steps, then ``horizon`` steps imagined with the recorded actions, the
  way the actor's imagination runs): reward R² and target explained variance at each imagined step, and
  the imagined discounted return of the window against the real one;
- **autoencoder** (MWM only): the AE's own reward head's R² from single frames, with the masking it trains
  with and unmasked. Where it beats the world model's filtering R², the tokens hold reward information
  that the RSSM's latent loses.

Explained variance is 1 - SSE / SST: ``target_explained`` takes SST around each episode's own mean target
(0: as good as the episode's average frame, which already knows where that episode put the objects), and
``target_explained_overall`` around the mean over every episode read (0: the average frame of all of them).
Letters: W windows, T steps, H imagined steps, F features.
"""

from __future__ import annotations

import os
import pathlib

import numpy as np
import torch

from sb3_mwm.common.distributions import categorical_kl, symexp, symlog


def load_run_model(folder: str | os.PathLike):
    """The MWM or DreamerV2 model of a run folder's ``checkpoint.zip``, on the CPU, without an env.

    Raises ``FileNotFoundError`` where the folder has no checkpoint and ``ValueError`` where the file is not
    a model this library loads (the message says which)."""
    from sb3_mwm.loading import load_model

    checkpoint = pathlib.Path(folder) / "checkpoint.zip"
    if not checkpoint.exists():
        raise FileNotFoundError(f"{folder} has no checkpoint.zip (was the run started with the benchmark runner?)")
    return load_model(checkpoint)


def replay_episodes(
    folder: str | os.PathLike, count: int, pick: str = "last", env: int = 0
) -> list[dict[str, np.ndarray]]:
    """``count`` complete episodes of a replay saved by ``SequenceReplayBuffer.save``: the last ones
    (``pick="last"``, the newest policy's) or ones spread evenly from the oldest to the newest (``"spread"``).

    Each is a dict of (T, ...) arrays in replay rows: ``observation`` (uint8), ``action`` (the one that led
    to the row's frame, zero on the first row) and ``reward`` (received on arriving there).
    """
    if pick not in ("last", "spread"):
        raise ValueError(f"pick must be 'last' or 'spread', got {pick!r}")
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    from sb3_mwm.common.buffers import saved_replay_meta

    folder = pathlib.Path(folder)
    meta = saved_replay_meta(folder)
    count_written, capacity = meta["count"][env], meta["capacity"]
    starts = list(meta["episode_starts"][env])
    low = max(count_written - capacity, 0)
    # A complete episode starts after the oldest surviving row and ends where the next one starts.
    bounds = [(s, e) for s, e in zip(starts[:-1], starts[1:]) if s >= low]
    if meta["needs_first"][env] and starts and starts[-1] >= low:  # the newest episode ended too
        bounds.append((starts[-1], count_written))
    if not bounds:
        raise ValueError(f"The replay at {folder} holds no complete episode")
    arrays = {name: np.load(folder / f"{name}.npy", mmap_mode="r") for name in ("observation", "action", "reward")}
    if pick == "last":
        chosen = bounds[-count:]
    else:
        chosen = [bounds[i] for i in spread_indices(len(bounds), count)]
    episodes = []
    for start, end in chosen:
        rows = np.arange(start, end) % capacity
        episodes.append({name: np.asarray(array[rows, env]) for name, array in arrays.items()})
    return episodes


def spread_indices(length: int, count: int) -> np.ndarray:
    """Up to ``count`` distinct indices into ``length`` items, spread evenly from the first to the last."""
    return np.unique(np.linspace(0, length - 1, min(count, length)).round().astype(int))


def discounted_sums(reward: np.ndarray, gamma: float, length: int | None = None) -> np.ndarray:
    """(..., T) rewards -> (..., T) sums of ``gamma``-discounted rewards from each step on: over the next
    ``length`` steps (starting with the step itself), or to the end where ``length`` is ``None``."""
    reward = np.asarray(reward, np.float64)
    steps = reward.shape[-1]
    length = steps if length is None else length
    weights = gamma ** np.arange(length)
    out = np.zeros_like(reward)
    for k in range(length):
        out[..., : steps - k] += weights[k] * reward[..., k:]
    return out


def _top_rewards(pred: np.ndarray, true: np.ndarray, share: float = 0.1) -> dict[str, float]:
    """Mean error (prediction - real) and mean real reward over the steps of the top ``share`` of real rewards."""
    top = true >= np.quantile(true, 1.0 - share)
    return {
        "reward_top": float(true[top].mean()),
        "reward_bias_top": float((pred[top] - true[top]).mean()),
    }


def _r2(pred: np.ndarray, true: np.ndarray) -> float:
    sst = float(((true - true.mean()) ** 2).sum())
    return float("nan") if sst == 0 else 1.0 - float(((pred - true) ** 2).sum()) / sst


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.ravel(a), np.ravel(b)
    if a.std() == 0 or b.std() == 0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


class _Moments:
    """Running sums of targets and their squares over samples (the first dim), for their variance around
    the mean over every sample seen."""

    def __init__(self):
        self.n, self.total, self.squares = 0, 0.0, 0.0

    def add(self, target: torch.Tensor) -> None:
        values = target.double()
        self.n += values.shape[0]
        self.total = self.total + values.sum(0)
        self.squares = self.squares + (values**2).sum(0)

    def sst(self, keep: int = 0) -> np.ndarray:
        """Sum of squares around the mean, summed over every dim after the first ``keep`` ones."""
        spread = self.squares - self.total**2 / self.n
        return (spread.flatten(keep).sum(-1) if keep else spread.sum()).cpu().numpy()


def _squared_error(pred: torch.Tensor, target: torch.Tensor, lead: int) -> np.ndarray:
    """Sum of squared errors over every dim after the first ``lead`` ones, in float64 on the host."""
    return ((pred.float() - target.float()) ** 2).flatten(lead).sum(-1).double().cpu().numpy()


@torch.no_grad()
def world_model_diagnostics(
    policy,
    episodes: list[dict[str, np.ndarray]],
    context: int = 5,
    horizon: int | None = None,
    stride: int = 5,
    seed: int = 0,
    keep_features: bool = False,
) -> dict:
    """Filtering and open-loop measures of ``policy``'s world model on ``episodes`` (see the module docstring).

    ``horizon`` defaults to the policy's imagination horizon; windows of ``context + horizon`` steps start
    every ``stride`` steps. Posterior and prior states are sampled, as in training, from ``seed``. With
    ``keep_features``, the result's ``features`` holds, per episode, the world model's embedding and
    posterior feature of every step after the first (``(T - 1, E)``, ``(T - 1, F)``) and the reward there.
    """
    config = policy.config
    horizon = config.horizon if horizon is None else horizon
    length = context + horizon
    if context < 1 or horizon < 1 or stride < 1:
        raise ValueError(f"context, horizon and stride must be >= 1, got {context}, {horizon}, {stride}")
    short = [len(e["reward"]) for e in episodes if len(e["reward"]) < length]
    if not episodes or short:
        raise ValueError(f"Need episodes of at least context + horizon = {length} steps; got lengths {short or []}")
    torch.manual_seed(seed)
    world_model, rssm, device = policy.world_model, policy.world_model.rssm, policy.device
    gamma = config.gamma
    filtering = {name: [] for name in ("reward", "pred_reward", "sse", "sst", "kl", "value", "return")}
    open_loop = {name: [] for name in ("reward", "pred_reward", "sse", "sst")}
    filtering_moments, open_loop_moments = _Moments(), _Moments()  # for the explained variance overall
    kept = {"embedding": [], "latent": [], "reward": []}
    for episode in episodes:
        steps = len(episode["reward"])
        frames = torch.as_tensor(episode["observation"], device=device)[None]  # (1, T, C, H, W) uint8
        action = torch.as_tensor(episode["action"], device=device, dtype=torch.float32)[None]
        is_first = torch.zeros(1, steps, device=device)
        is_first[:, 0] = 1
        reward = np.asarray(episode["reward"], np.float64)
        inputs, target = policy.model_inputs(frames)  # (1, T, ...) each
        episode_mean = target.float().mean(1, keepdim=True)
        with policy.autocast():
            embed = world_model.encoder(inputs)  # (1, T, E): per frame, so the windows index it too
            post, prior = rssm.observe(embed, action, is_first)
            feature = rssm.feature(post)  # (1, T, F)
            reconstruction = world_model.decoder(feature)
            pred_reward = world_model.reward(feature)
            value = policy.actor_critic.critic(feature)
        kl = categorical_kl(post["logits"].float(), prior["logits"].float())  # (1, T)
        # The value at t estimates the return from step t + 1 on; the episode's time limit truncates the
        # real one, so only steps with at least 1 / (1 - gamma) steps left are compared.
        returns = discounted_sums(reward[1:], gamma)
        valued = max(steps - 1 - round(1 / (1 - gamma)), 1)
        filtering["reward"].append(reward[1:])
        filtering["pred_reward"].append(pred_reward[0, 1:].float().cpu().numpy())
        filtering["sse"].append(_squared_error(reconstruction[0], target[0], 1))
        filtering["sst"].append(_squared_error(target[0], episode_mean[0].expand_as(target[0]), 1))
        filtering_moments.add(target[0])
        filtering["kl"].append(kl[0, 1:].cpu().numpy())
        filtering["value"].append(value[0, :valued].float().cpu().numpy())
        filtering["return"].append(returns[:valued])
        if keep_features:
            kept["embedding"].append(embed[0, 1:].float().cpu().numpy())
            kept["latent"].append(feature[0, 1:].float().cpu().numpy())
            kept["reward"].append(reward[1:])

        first = np.arange(0, steps - length + 1, stride)
        rows = torch.as_tensor(first[:, None] + np.arange(length), device=device)  # (W, L)
        window_is_first = torch.zeros(len(first), length, device=device)
        window_is_first[:, 0] = 1
        with policy.autocast():
            post, _ = rssm.observe(
                embed[0][rows][:, :context], action[0][rows][:, :context], window_is_first[:, :context]
            )
            last = {key: value[:, -1] for key, value in post.items()}
            imagined = rssm.feature(rssm.imagine(action[0][rows][:, context:], last))  # (W, H, F)
            predicted = world_model.decoder(imagined)
            imagined_reward = world_model.reward(imagined)
        window_target = target[0][rows][:, context:]
        open_loop["reward"].append(reward[rows[:, context:].cpu().numpy()])
        open_loop["pred_reward"].append(imagined_reward.float().cpu().numpy())
        open_loop["sse"].append(_squared_error(predicted, window_target, 2))
        open_loop["sst"].append(_squared_error(window_target, episode_mean.expand_as(window_target), 2))
        open_loop_moments.add(window_target)

    autoencoder = getattr(policy, "autoencoder", None)
    ae_reward = {"masked": [], "unmasked": []}
    if autoencoder is not None and autoencoder.reward_head is not None:
        for episode in episodes:
            frames = torch.as_tensor(episode["observation"], device=device)[1:]  # (T - 1, C, H, W)
            for name, ratio in (("masked", config.mask_ratio), ("unmasked", 0.0)):
                with policy.autocast():
                    _, predicted = autoencoder.decode(*autoencoder.encode(frames, ratio))
                ae_reward[name].append(symexp(predicted.float()).cpu().numpy())

    filt = {name: np.concatenate(values) for name, values in filtering.items()}
    loop = {name: np.concatenate(values) for name, values in open_loop.items()}  # (W, H) each
    weights = gamma ** np.arange(horizon)
    real_return, pred_return = loop["reward"] @ weights, loop["pred_reward"] @ weights
    out = {
        "episodes": len(episodes),
        "steps": int(sum(len(e["reward"]) for e in episodes)),
        "windows": int(len(loop["reward"])),
        "context": context,
        "horizon": horizon,
        "stride": stride,
        "mean_reward": float(filt["reward"].mean()),
        "max_reward": float(filt["reward"].max()),
        "filtering": {
            "reward_r2": _r2(filt["pred_reward"], filt["reward"]),
            "reward_corr": _corr(filt["pred_reward"], filt["reward"]),
            "reward_mae": float(np.abs(filt["pred_reward"] - filt["reward"]).mean()),
            "reward_r2_symlog": _r2(
                *(symlog(torch.from_numpy(x)).numpy() for x in (filt["pred_reward"], filt["reward"]))
            ),
            **_top_rewards(filt["pred_reward"], filt["reward"]),
            "target_explained": 1.0 - filt["sse"].sum() / filt["sst"].sum(),
            "target_explained_overall": float(1.0 - filt["sse"].sum() / filtering_moments.sst()),
            "kl": float(filt["kl"].mean()),
            "value_corr": _corr(filt["value"], filt["return"]),
        },
        "autoencoder": {
            f"reward_r2_{name}": _r2(np.concatenate(values), filt["reward"]) for name, values in ae_reward.items()
        }
        if ae_reward["masked"]
        else None,
        "open_loop": {
            "reward_r2": [_r2(loop["pred_reward"][:, h], loop["reward"][:, h]) for h in range(horizon)],
            "reward_corr": [_corr(loop["pred_reward"][:, h], loop["reward"][:, h]) for h in range(horizon)],
            "target_explained": (1.0 - loop["sse"].sum(0) / loop["sst"].sum(0)).tolist(),
            "target_explained_overall": (1.0 - loop["sse"].sum(0) / open_loop_moments.sst(keep=1)).tolist(),
            "return_r2": _r2(pred_return, real_return),
            "return_corr": _corr(pred_return, real_return),
            "return_ratio": float(pred_return.mean() / real_return.mean()) if real_return.mean() else float("nan"),
            "real_return": float(real_return.mean()),
            "predicted_return": float(pred_return.mean()),
        },
    }
    if keep_features:
        out["features"] = kept
    return out


TRAINING_LOG_COLUMNS = ("time/total_timesteps", "time/episodes", "rollout/ep_rew_mean", "rollout/ep_len_mean")
"""Columns of a run's ``training_log.csv`` that :func:`training_reward_stretches` reads."""


def _logged(row: dict, columns: tuple[str, ...]) -> tuple[float, ...] | None:
    """A training-log row's ``columns`` as numbers, or ``None`` where one is empty or absent (rows written
    at other moments leave other cells empty)."""
    try:
        return tuple(float(row.get(column)) for column in columns)
    except (TypeError, ValueError):
        return None


def training_reward_stretches(rows: list[dict], every: int, window: int = 100) -> list[dict]:
    """Reward a step of the training episodes that ended in each stretch of ``every`` policy steps.

    ``rows`` are a run's training-log rows (``csv.DictReader`` of ``training_log.csv``). SB3 logs the mean
    return and length of the last ``window`` episodes (``stats_window_size``); while no more than
    ``window`` have ended, those means are over all of them, so mean × episodes is a running total and
    the difference of two totals is the return (and the steps) of the episodes between them. Each entry:
    ``end`` (policy steps), ``episodes`` ended in the stretch and their ``reward_per_step``, both ``None``
    where no row lies within an eighth of ``every`` of either end or the episodes pass the window; and
    ``imagined_reward``, the actor's imagined reward a step in reward units at the row nearest ``end``
    (the logged value times the running reward magnitude it was divided by), ``None`` where not logged.
    """
    if every <= 0:
        raise ValueError(f"every must be a positive number of policy steps, got {every}")
    missing = [column for column in TRAINING_LOG_COLUMNS if not any(column in row for row in rows)]
    if missing:  # every column is missing from an empty log
        raise ValueError(f"the training log lacks {missing}; it needs {list(TRAINING_LOG_COLUMNS)}")
    logged = {}  # policy step -> (episodes, their total return, their total steps, imagined reward a step)
    for row in rows:
        values = _logged(row, TRAINING_LOG_COLUMNS)
        if values is None:
            continue
        step, episodes, mean_return, mean_length = int(values[0]), int(values[1]), values[2], values[3]
        scaled = _logged(row, ("train/imagined_reward", "train/reward_magnitude"))
        imagined = scaled[0] * scaled[1] if scaled is not None else None
        logged[step] = (episodes, mean_return * episodes, mean_length * episodes, imagined)

    def nearest(step: int):
        close = [logged_step for logged_step in logged if abs(logged_step - step) <= every // 8]
        return logged[min(close, key=lambda logged_step: abs(logged_step - step))] if close else None

    start = (0, 0.0, 0.0, None)  # nothing has ended before the first step
    stretches = []
    for end in range(every, max(logged, default=0) + every // 8 + 1, every):
        after = nearest(end)
        entry = {"end": end, "episodes": None, "reward_per_step": None, "imagined_reward": None}
        if after is not None:
            entry["imagined_reward"] = after[3]
            if start is not None and after[0] <= window and after[0] > start[0]:
                entry["episodes"] = after[0] - start[0]
                entry["reward_per_step"] = (after[1] - start[1]) / (after[2] - start[2])
        stretches.append(entry)
        start = after
    return stretches


WORLD_MODEL_LOSS_COLUMNS = ("train/reconstruction_loss", "train/reward_loss", "train/kl_loss")


def world_model_loss_terms(rows: list[dict], start: int, end: int) -> dict:
    """Mean of each world-model loss term over the training-log rows logged from policy step ``start`` to
    ``end`` (inclusive), and the reward term's size against the reconstruction term's.

    ``rows`` as for :func:`training_reward_stretches`. Keys: ``reconstruction``, ``reward``, ``kl`` (the
    logged loss values, before their weights), ``reward_share`` (reward / reconstruction: a proxy for how
    much of the world model's gradient into its latent the reward carries, since both losses are summed
    with weight 1 by default) and ``rows`` (how many rows were averaged); the terms are ``None`` where no
    row in the range logs them.
    """
    if start > end:
        raise ValueError(f"start must not exceed end, got {start} > {end}")
    kept = []  # (reconstruction, reward, kl) of each training row in the range
    for row in rows:
        values = _logged(row, ("time/total_timesteps", *WORLD_MODEL_LOSS_COLUMNS))
        if values is not None and start <= int(values[0]) <= end:
            kept.append(values[1:])
    reconstruction, reward, kl = (sum(terms) / len(kept) for terms in zip(*kept)) if kept else (None, None, None)
    share = reward / reconstruction if kept and reconstruction else None
    return {"reconstruction": reconstruction, "reward": reward, "kl": kl, "reward_share": share, "rows": len(kept)}
