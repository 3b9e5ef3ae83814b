"""Sequence replay for world models: uint8 frames per env and episode, fixed-length windows."""

from __future__ import annotations

import json
import logging
import os
import pathlib
import shutil
import tempfile
import weakref
from typing import NamedTuple

import numpy as np
import torch
from gymnasium import spaces

logger = logging.getLogger(__name__)

_FIELDS = ("observation", "action", "reward", "is_first", "is_terminal")
_COPY_CHUNK = 4096  # rows per chunk when copying to or from disk


_TORCH_DTYPES = {np.uint8: torch.uint8, np.float32: torch.float32, np.bool_: torch.bool}
_NUMPY_DTYPES = {torch_dtype: np.dtype(numpy_dtype) for numpy_dtype, torch_dtype in _TORCH_DTYPES.items()}


class SequenceBatch(NamedTuple):
    """(B, T, ...) windows; ``action[t]`` is the action that led to ``observation[t]``.

    numpy arrays, or tensors already on the device for ``storage="device"``.
    """

    observation: np.ndarray | torch.Tensor
    action: np.ndarray | torch.Tensor
    reward: np.ndarray | torch.Tensor
    is_first: np.ndarray | torch.Tensor
    is_terminal: np.ndarray | torch.Tensor


def available_memory() -> int:
    """Bytes of memory available to new allocations."""
    try:
        import psutil

        return int(psutil.virtual_memory().available)
    except ImportError:  # pragma: no cover - psutil ships with SB3's usual installs
        with open("/proc/meminfo") as meminfo:
            for line in meminfo:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    return 0  # pragma: no cover


def saved_replay_meta(path: str | os.PathLike) -> dict:
    """The metadata of a replay saved by :meth:`SequenceReplayBuffer.save` (capacity, per-env counts and
    episode starts, ...); ``FileNotFoundError`` where ``path`` holds none."""
    meta_file = pathlib.Path(path) / "meta.json"
    if not meta_file.exists():
        raise FileNotFoundError(f"{path} is not a saved replay (no meta.json)")
    return json.loads(meta_file.read_text())


class SequenceReplayBuffer:
    """Stores every env's stream of steps and samples (B, T) windows from it.

    Each row is one observation with the action that led to it, the reward received on arriving
    there, ``is_first`` (an episode's first observation, action and reward zero) and
    ``is_terminal`` (a true terminal state; a time-limit truncation is not one). Episodes end with
    their final observation (VecEnv's ``terminal_observation``) and the next one starts with an
    ``is_first`` row, so a window that runs past an episode end always carries the flag: the RSSM
    resets there, nothing is crossed silently. Windows start inside an episode chosen uniformly;
    ``prioritize_ends`` favours windows that end at the episode's end (the authors' replay).

    :param buffer_size: capacity in rows (policy steps) over all envs.
    :param observation_space: the (C, H, W) uint8 image space (or a Dict holding it at ``image_key``).
    :param action_space: a Box.
    :param n_envs: number of parallel envs.
    :param prioritize_ends: favour windows ending at episode ends.
    :param storage: ``"memory"``, ``"disk"`` (np.memmap files in ``directory``), ``"auto"`` (memory if
        the estimate fits in half the available memory, else disk), or ``"device"``: torch tensors on
        ``device`` (a GPU-resident replay: sampling gathers on the GPU and only the indices travel).
    :param directory: where disk storage lives (a new temporary folder by default).
    :param image_key: the image entry of Dict observations.
    :param seed: seed of the sampling generator.
    :param device: where ``storage="device"`` keeps the replay.
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        n_envs: int = 1,
        prioritize_ends: bool = True,
        storage: str = "auto",
        directory: str | os.PathLike | None = None,
        image_key: str | None = None,
        seed: int | None = None,
        device: torch.device | str = "cpu",
    ):
        if storage not in ("memory", "disk", "auto", "device"):
            raise ValueError(f"storage must be 'memory', 'disk', 'auto' or 'device', got {storage!r}")
        self.device = torch.device(device)
        self.n_envs = n_envs
        self.capacity = max(buffer_size // n_envs, 1)
        self.buffer_size = self.capacity * n_envs
        self.image_key = image_key
        image_space = observation_space[image_key] if image_key is not None else observation_space
        self.obs_shape = tuple(image_space.shape)
        self.action_dim = int(np.prod(action_space.shape))
        self.prioritize_ends = prioritize_ends
        self.rng = np.random.default_rng(seed)
        row_bytes = int(np.prod(self.obs_shape)) + 4 * self.action_dim + 4 + 2
        self.nbytes = self.buffer_size * row_bytes
        self.storage = self._choose_storage(storage)
        self.directory = None
        shapes = {
            "observation": ((self.capacity, n_envs, *self.obs_shape), np.uint8),
            "action": ((self.capacity, n_envs, self.action_dim), np.float32),
            "reward": ((self.capacity, n_envs), np.float32),
            "is_first": ((self.capacity, n_envs), np.bool_),
            "is_terminal": ((self.capacity, n_envs), np.bool_),
        }
        if self.storage == "disk":
            self.directory = pathlib.Path(directory or tempfile.mkdtemp(prefix="sb3_mwm_replay_"))
            self.directory.mkdir(parents=True, exist_ok=True)
            if directory is None:
                # A folder we made ourselves goes away with the buffer (or at exit); a user's folder stays.
                weakref.finalize(self, shutil.rmtree, str(self.directory), ignore_errors=True)
            free = shutil.disk_usage(self.directory).free
            if self.nbytes > free:
                raise MemoryError(
                    f"Replay of {self.buffer_size:,} steps needs {self.nbytes / 2**30:.1f} GiB on disk but "
                    f"{self.directory} has {free / 2**30:.1f} GiB free: lower buffer_size or choose another directory."
                )
            self.data = {
                name: np.lib.format.open_memmap(self.directory / f"{name}.npy", "w+", dtype, shape)
                for name, (shape, dtype) in shapes.items()
            }
        elif self.storage == "device":
            self.data = {
                name: torch.zeros(shape, dtype=_TORCH_DTYPES[dtype], device=self.device)
                for name, (shape, dtype) in shapes.items()
            }
        else:
            # np.zeros maps pages lazily: memory is used as the replay fills.
            self.data = {name: np.zeros(shape, dtype) for name, (shape, dtype) in shapes.items()}
        self.count = np.zeros(n_envs, np.int64)  # rows ever written, per env
        self.needs_first = np.ones(n_envs, np.bool_)  # the next add starts a new episode
        self.episode_starts: list[list[int]] = [[] for _ in range(n_envs)]  # absolute rows, per env

    def _choose_storage(self, storage: str) -> str:
        if storage == "device" and self.device.type == "cuda":
            free = torch.cuda.mem_get_info(self.device)[0]
            if self.nbytes > 0.8 * free:
                raise MemoryError(
                    f"A replay of {self.buffer_size:,} steps needs {self.nbytes / 2**30:.1f} GiB but {self.device} "
                    f"has {free / 2**30:.1f} GiB free (the networks need the rest): lower buffer_size or use "
                    "replay_storage='memory'."
                )
            return storage
        available = available_memory()
        fits = self.nbytes <= 0.9 * available
        if storage in ("memory", "device") and not fits:  # a CPU "device" replay is host memory too
            raise MemoryError(
                f"A replay of {self.buffer_size:,} steps of {self.obs_shape} uint8 frames needs "
                f"{self.nbytes / 2**30:.1f} GiB but only {available / 2**30:.1f} GiB of memory is available: "
                "pass replay_storage='disk' (np.memmap files) or a smaller buffer_size."
            )
        if storage == "auto":
            storage = "memory" if self.nbytes <= 0.5 * available else "disk"
            if storage == "disk":
                logger.warning(
                    "Replay needs %.1f GiB (%.1f GiB of memory available): storing it on disk.",
                    self.nbytes / 2**30,
                    available / 2**30,
                )
        return storage

    # --- filling ---
    def size(self) -> int:
        """Rows currently stored over all envs."""
        return int(np.minimum(self.count, self.capacity).sum())

    def _write(self, envs: np.ndarray, observation, action, reward, is_first, is_terminal) -> None:
        rows = self.count[envs] % self.capacity
        values = {"observation": observation, "action": action, "reward": reward}
        values.update(is_first=is_first, is_terminal=is_terminal)
        if self.storage == "device":
            rows, envs_index = self._tensor(rows), self._tensor(envs)
            for name, value in values.items():
                array = self.data[name]
                array[rows, envs_index] = torch.as_tensor(np.asarray(value), device=self.device).to(array.dtype)
        else:
            for name, value in values.items():
                self.data[name][rows, envs] = value
        self.count[envs] += 1

    def _tensor(self, index: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(index, device=self.device)

    def _image(self, observation):
        return observation[self.image_key] if self.image_key is not None else observation

    def add(self, obs, next_obs, action, reward, dones, infos) -> None:
        """Store one VecEnv step (SB3's ``ReplayBuffer.add`` signature).

        ``next_obs`` must hold each done env's terminal observation (SB3's ``_store_transition`` does
        this); ``obs`` is written first where an episode starts.
        """
        obs, next_obs = np.asarray(self._image(obs)), np.asarray(self._image(next_obs))
        action = np.asarray(action, np.float32).reshape(self.n_envs, self.action_dim)
        starting = np.flatnonzero(self.needs_first)
        if starting.size:
            for env in starting:
                self.episode_starts[env].append(int(self.count[env]))
            zeros = np.zeros((starting.size, self.action_dim), np.float32)
            self._write(starting, obs[starting], zeros, 0.0, True, False)
        dones = np.asarray(dones, np.bool_).reshape(self.n_envs)
        truncated = np.array([bool(info.get("TimeLimit.truncated", False)) for info in infos])
        envs = np.arange(self.n_envs)
        reward = np.asarray(reward, np.float32).reshape(self.n_envs)
        self._write(envs, next_obs, action, reward, False, dones & ~truncated)
        self.needs_first = dones.copy()

    def start_new_episodes(self) -> None:
        """The envs were reset outside ``add``: the next step of every env starts an episode."""
        self.needs_first[:] = True

    # --- sampling ---
    def _valid_range(self) -> tuple[np.ndarray, np.ndarray]:
        high = self.count.copy()
        return np.maximum(high - self.capacity, 0), high  # [low, high) absolute rows, per env

    def _episodes(self, length: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        low, high = self._valid_range()
        envs, starts, ends = [], [], []
        for env in range(self.n_envs):
            if high[env] - low[env] < length:
                continue
            episode_starts = np.asarray(self.episode_starts[env], np.int64)
            episode_ends = np.append(episode_starts[1:], high[env])
            alive = episode_ends > low[env]  # episodes not wholly overwritten
            envs.append(np.full(alive.sum(), env))
            starts.append(np.maximum(episode_starts[alive], low[env]))
            ends.append(episode_ends[alive])
        if not envs:
            longest = int((high - low).max()) if self.n_envs else 0
            raise ValueError(
                f"Cannot sample windows of {length} steps: the longest env stream in the replay has {longest} "
                "steps. Collect more steps first (learning_starts), use a shorter batch_length, or, after "
                "MWM.load(), restore the replay with load_replay_buffer()."
            )
        return np.concatenate(envs), np.concatenate(starts), np.concatenate(ends)

    def sample(self, batch_size: int, length: int) -> SequenceBatch:
        """(batch_size, length) windows; ``is_first`` is set on each window's first step."""
        rows, columns = self._window_rows(batch_size, length)
        batch = {name: self.data[name][rows, columns] for name in _FIELDS}
        batch["is_first"][:, 0] = True
        return SequenceBatch(**batch)

    def _window_rows(self, batch_size: int, length: int):
        """The (row, env) indices of ``batch_size`` windows of ``length`` steps: (B, T) and (B, 1)."""
        envs, starts, ends = self._episodes(length)
        pick = self.rng.integers(len(envs), size=batch_size)
        env, start, end = envs[pick], starts[pick], ends[pick]
        span = end - start
        positions = np.maximum(span - length + 1, 1)
        if self.prioritize_ends:
            positions = positions + length  # the authors' trick: draw past the end, then clip
        offset = np.minimum(self.rng.integers(0, positions), np.maximum(span - length, 0))
        first = start + offset
        # An episode shorter than the window continues into the next one (flagged by is_first); at the
        # newest episode of an env the window shifts back into the previous one instead.
        low, high = self._valid_range()
        first = np.clip(first, low[env], high[env] - length)
        rows = (first[:, None] + np.arange(length)) % self.capacity  # (B, T)
        columns = env[:, None]
        if self.storage == "device":
            rows, columns = self._tensor(rows), self._tensor(columns)  # the only transfer: the indices
        return rows, columns

    def sample_frames(self, batch_size: int, window: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``batch_size`` frames with their rewards: ((B, C, H, W), (B,)).

        Drawn uniformly by default; with ``window``, as the consecutive steps of ``ceil(B / window)`` windows
        of ``window`` steps drawn as :meth:`sample` draws them (the authors' AE batches: their chunks of the
        stream of world-model sequences, which favours episode ends with ``prioritize_ends``).
        """
        if window is not None:
            rows, columns = self._window_rows(-(-batch_size // window), window)
            frames, reward = self.data["observation"][rows, columns], self.data["reward"][rows, columns]
            return frames.reshape(-1, *frames.shape[2:])[:batch_size], reward.reshape(-1)[:batch_size]
        low, high = self._valid_range()
        sizes = high - low
        if sizes.sum() == 0:
            raise ValueError("The replay is empty: collect steps before sampling.")
        env = self.rng.choice(self.n_envs, size=batch_size, p=sizes / sizes.sum())
        row = (low[env] + self.rng.integers(0, sizes[env])) % self.capacity
        if self.storage == "device":
            row, env = self._tensor(row), self._tensor(env)
        return self.data["observation"][row, env], self.data["reward"][row, env]

    # --- persistence ---
    def save(self, path: str | os.PathLike) -> None:
        """Write the replay, unfinished episodes included, to the folder ``path``."""
        path = pathlib.Path(path)
        path.mkdir(parents=True, exist_ok=True)
        filled = int(min(self.count.max(initial=0), self.capacity))
        for name, array in self.data.items():
            dtype = _NUMPY_DTYPES[array.dtype] if isinstance(array, torch.Tensor) else array.dtype
            out = np.lib.format.open_memmap(path / f"{name}.npy", "w+", dtype, (filled, *array.shape[1:]))
            for begin in range(0, filled, _COPY_CHUNK):
                end = min(begin + _COPY_CHUNK, filled)
                chunk = array[begin:end]
                out[begin:end] = chunk.cpu().numpy() if isinstance(chunk, torch.Tensor) else chunk
            out.flush()
            del out
        meta = {
            "capacity": self.capacity,
            "n_envs": self.n_envs,
            "obs_shape": list(self.obs_shape),
            "action_dim": self.action_dim,
            "count": self.count.tolist(),
            "needs_first": self.needs_first.tolist(),
            "episode_starts": self.episode_starts,
            "rng": self.rng.bit_generator.state,
        }
        (path / "meta.json").write_text(json.dumps(meta))

    def load(self, path: str | os.PathLike) -> None:
        """Read a replay written by :meth:`save` into this buffer: the same shapes, and the same capacity or,
        where the saved replay never wrapped around, a larger one (a run resumed to a larger budget)."""
        path = pathlib.Path(path)
        meta = saved_replay_meta(path)
        mine = (self.n_envs, list(self.obs_shape), self.action_dim)
        theirs = (meta["n_envs"], meta["obs_shape"], meta["action_dim"])
        if mine != theirs:
            raise ValueError(f"Saved replay (n_envs, obs shape, action dim) = {theirs} does not match this one {mine}")
        written = max(meta["count"], default=0)  # rows ever written to the fullest env
        if self.capacity < meta["capacity"] or (self.capacity != meta["capacity"] and written > meta["capacity"]):
            raise ValueError(
                f"Saved replay of capacity {meta['capacity']:,} per env ({written:,} rows "
                f"written) cannot be read into capacity {self.capacity:,}: a replay loads into the same capacity "
                "or, if it never wrapped around, a larger one"
            )
        for name, array in self.data.items():
            source = np.load(path / f"{name}.npy", mmap_mode="r")
            for begin in range(0, len(source), _COPY_CHUNK):
                end = min(begin + _COPY_CHUNK, len(source))
                chunk = source[begin:end]
                if isinstance(array, torch.Tensor):
                    chunk = torch.from_numpy(np.ascontiguousarray(chunk)).to(self.device)
                array[begin:end] = chunk
        self.count = np.asarray(meta["count"], np.int64)
        self.needs_first = np.asarray(meta["needs_first"], np.bool_)
        self.episode_starts = [list(map(int, starts)) for starts in meta["episode_starts"]]
        self.rng.bit_generator.state = meta["rng"]
