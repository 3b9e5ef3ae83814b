"""What the agent learned, as pictures: AE reconstruction grids, open-loop predictions, rollouts.

Images are float tensors in [0, 1], channel-first, ready for SB3's ``Image`` / ``Video`` logger values.
"""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
import torch


def _tile_rows(rows: list[torch.Tensor]) -> torch.Tensor:
    """[(N, C, H, W)] rows -> (C, len(rows) * H, N * W)."""
    return torch.cat([torch.cat(list(row), -1) for row in rows], -2)


@torch.no_grad()
def reconstruction_grid(autoencoder, frames: torch.Tensor, mask_ratio: float | None = None) -> torch.Tensor:
    """Rows input / masked input / reconstruction for (N, C, H, W) uint8 frames -> (C, 3H, NW) in [0, 1]."""
    out = autoencoder.reconstruct(frames, mask_ratio)
    images = frames.float() / 255.0
    masked = images * out["mask"] + 0.3 * (1 - out["mask"])  # dropped tokens shown grey
    return _tile_rows([images, masked, out["reconstruction"]])


def prediction_video(true: torch.Tensor, predicted: torch.Tensor) -> torch.Tensor:
    """(B, T, C, H, W) true and predicted frames -> a (1, T, C, 3H, BW) video: rows true / predicted / error."""
    error = (true - predicted).abs()
    frames = [_tile_rows([true[:, t], predicted[:, t], error[:, t]]) for t in range(true.shape[1])]
    return torch.stack(frames)[None].clamp(0, 1)


def to_uint8_hwc(image: torch.Tensor) -> np.ndarray:
    """A (C, H, W) or (T, C, H, W) float image in [0, 1] -> uint8 channel-last numpy."""
    array = (image.clamp(0, 1) * 255).round().to(torch.uint8).cpu().numpy()
    return np.moveaxis(array, -3, -1)


def rollout(
    model,
    env: gym.Env,
    episodes: int = 1,
    deterministic: bool = True,
    seed: int | None = 0,
    render=False,
    sample_posterior: bool | None = None,
    episode_seeds: list[int] | None = None,
):
    """Run ``episodes`` episodes with the model's recurrent ``predict``.

    Returns a list of dicts with ``observations`` (T+1, H, W, C) uint8, ``actions`` (T, A) in [-1, 1]
    (the policy's scale), ``return``, ``success`` and, with ``render``, ``frames`` from ``env.render()``.
    With a ``seed``, episode ``k`` resets the env with ``seed + k`` (or ``episode_seeds[k]``) and torch's
    generator starts from ``seed``, so the rollout repeats exactly even where the posterior is sampled
    (``sample_posterior=True``, the authors' protocol); the caller's generator state is restored
    afterwards, so that a run's training draws are the same with or without evaluations.
    """
    if episode_seeds is not None:
        if len(episode_seeds) != episodes:
            raise ValueError(f"episode_seeds has {len(episode_seeds)} seeds for {episodes} episodes")
        if seed is None:
            raise ValueError("episode_seeds needs a seed for torch's generator too")
    device = getattr(model, "device", torch.device("cpu"))
    cuda = [torch.cuda.current_device() if device.index is None else device.index] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=cuda):
        if seed is not None:
            torch.manual_seed(seed)
        seeds = episode_seeds or [None if seed is None else seed + k for k in range(episodes)]
        return _rollout(model, env, seeds, deterministic, render, sample_posterior)


def _rollout(model, env: gym.Env, seeds: list, deterministic: bool, render: bool, sample_posterior) -> list[dict]:
    results = []
    extra = {} if sample_posterior is None else {"sample_posterior": sample_posterior}  # any SB3 model otherwise
    for episode_seed in seeds:
        obs, _ = env.reset(seed=episode_seed)
        state, start = None, np.array([True])
        observations, actions, frames = [obs], [], [env.render()] if render else []
        total, success, done = 0.0, False, False
        while not done:
            action, state = model.predict(obs, state=state, episode_start=start, deterministic=deterministic, **extra)
            start = np.array([False])
            obs, reward, terminated, truncated, info = env.step(action)
            observations.append(obs)
            actions.append(model.policy.scale_action(np.asarray(action).reshape(1, -1))[0])
            if render:
                frames.append(env.render())
            total += float(reward)
            success = success or bool(info.get("success", info.get("is_success", False)))
            done = terminated or truncated
        results.append(
            {
                "observations": np.stack(observations),
                "actions": np.stack(actions).astype(np.float32),
                "return": total,
                "success": success,
                "frames": np.stack(frames) if render else None,
            }
        )
    return results


def episode_batch(model, episode: dict) -> dict[str, torch.Tensor]:
    """One recorded episode as a (1, T+1) batch on the model's device (first step flagged)."""
    observations = torch.as_tensor(episode["observations"], device=model.device)
    observations = observations.permute(0, 3, 1, 2) if observations.shape[-1] == 3 else observations
    actions = np.concatenate([np.zeros_like(episode["actions"][:1]), episode["actions"]])
    is_first = torch.zeros(1, len(actions), device=model.device)
    is_first[:, 0] = 1
    return {
        "observation": observations[None],
        "action": torch.as_tensor(actions, device=model.device)[None],
        "is_first": is_first,
    }


def write_video(path: str | os.PathLike, frames: np.ndarray, fps: int = 20) -> None:
    """Write (T, H, W, C) uint8 frames to an .mp4 (or .gif) file."""
    import imageio

    path = os.fspath(path)
    if path.endswith(".gif"):
        imageio.mimsave(path, list(frames), duration=1 / fps)
        return
    with imageio.get_writer(path, fps=fps, macro_block_size=1) as writer:
        for frame in frames:
            writer.append_data(frame)
