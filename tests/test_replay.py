"""The sequence replay: episode boundaries, terminal observations, storage, persistence."""

import numpy as np
import pytest
from gymnasium import spaces

from sb3_mwm.common.buffers import SequenceBatch, SequenceReplayBuffer

OBS = spaces.Box(0, 255, (3, 64, 64), np.uint8)
ACT = spaces.Box(-1, 1, (2,), np.float32)


def frame(episode: int, step: int) -> np.ndarray:
    """A frame that encodes (episode, step) in its first two pixels."""
    out = np.zeros((3, 64, 64), np.uint8)
    out[0, 0, 0], out[0, 0, 1] = episode, step
    return out


def fill(buffer, lengths_per_env, terminated_last=False):
    """Run episodes of the given lengths in each env through ``add`` like SB3's VecEnv loop."""
    n_envs = buffer.n_envs
    episode = [0] * n_envs
    step = [0] * n_envs
    index = [0] * n_envs  # which episode of the env's list
    total = max(sum(lengths) for lengths in lengths_per_env)
    for _ in range(total):
        obs = np.stack([frame(10 * e + episode[e], step[e]) for e in range(n_envs)])
        dones, infos, next_obs = np.zeros(n_envs, bool), [], []
        for e in range(n_envs):
            step[e] += 1
            length = lengths_per_env[e][index[e] % len(lengths_per_env[e])]
            done = step[e] >= length
            next_obs.append(frame(10 * e + episode[e], step[e]))  # the terminal observation when done
            infos.append({"TimeLimit.truncated": done and not terminated_last})
            dones[e] = done
            if done:
                episode[e] += 1
                step[e] = 0
                index[e] += 1
        buffer.add(obs, np.stack(next_obs), np.ones((n_envs, 2)), np.ones(n_envs), dones, infos)


def check_windows(batch):
    episode = batch.observation[:, :, 0, 0, 0].astype(int)
    step = batch.observation[:, :, 0, 0, 1].astype(int)
    assert batch.is_first[:, 0].all()
    changes = episode[:, 1:] != episode[:, :-1]
    # Wherever the episode changes inside a window, the new episode's first step is flagged...
    assert (batch.is_first[:, 1:][changes]).all()
    assert (step[:, 1:][changes] == 0).all()
    # ... and inside one episode the steps are consecutive.
    assert (step[:, 1:][~changes] == step[:, :-1][~changes] + 1).all()
    # The first row of an episode has no action or reward.
    firsts = batch.is_first & (step == 0)
    assert (batch.reward[firsts] == 0).all() and (batch.action[firsts] == 0).all()


@pytest.mark.parametrize("prioritize_ends", [False, True])
def test_windows_never_cross_an_episode_unflagged(prioritize_ends):
    buffer = SequenceReplayBuffer(2000, OBS, ACT, n_envs=2, prioritize_ends=prioritize_ends, storage="memory", seed=0)
    fill(buffer, [[30, 5, 12, 40], [7, 25, 3]])  # episodes shorter and longer than the window
    for _ in range(20):
        check_windows(buffer.sample(16, 10))


def test_prioritize_ends_favours_windows_at_episode_ends():
    counts = {}
    for prioritize in (False, True):
        buffer = SequenceReplayBuffer(5000, OBS, ACT, prioritize_ends=prioritize, storage="memory", seed=1)
        fill(buffer, [[100]])
        batch = buffer.sample(4000, 10)
        last_step = batch.observation[:, -1, 0, 0, 1]
        counts[prioritize] = (last_step == 100).mean()
    assert counts[True] > 3 * counts[False]


def test_terminal_observations_and_flags():
    buffer = SequenceReplayBuffer(100, OBS, ACT, storage="memory")
    fill(buffer, [[4, 3]], terminated_last=True)
    stored_episode = buffer.data["observation"][:9, 0, 0, 0, 0]
    stored_step = buffer.data["observation"][:9, 0, 0, 0, 1]
    # Episode 0: reset frame + 4 steps (the last one its terminal observation), then episode 1.
    assert stored_episode.tolist() == [0, 0, 0, 0, 0, 1, 1, 1, 1]
    assert stored_step.tolist() == [0, 1, 2, 3, 4, 0, 1, 2, 3]
    assert buffer.data["is_first"][:9, 0].tolist() == [1, 0, 0, 0, 0, 1, 0, 0, 0]
    assert buffer.data["is_terminal"][:9, 0].tolist() == [0, 0, 0, 0, 1, 0, 0, 0, 1]
    truncated = SequenceReplayBuffer(100, OBS, ACT, storage="memory")
    fill(truncated, [[4]])
    assert not truncated.data["is_terminal"].any()  # a time limit is not a terminal state


def test_ring_wraps_and_sampling_stays_valid():
    buffer = SequenceReplayBuffer(60, OBS, ACT, storage="memory", seed=2)
    fill(buffer, [[23, 17, 31]] * 1)
    fill(buffer, [[23, 17, 31]])
    assert buffer.count[0] > buffer.capacity
    for _ in range(10):
        check_windows(buffer.sample(8, 12))


def test_too_little_data_is_a_clear_error():
    buffer = SequenceReplayBuffer(100, OBS, ACT, storage="memory")
    fill(buffer, [[5]])
    with pytest.raises(ValueError, match="Cannot sample windows of 50 steps"):
        buffer.sample(4, 50)


def test_sample_frames():
    buffer = SequenceReplayBuffer(100, OBS, ACT, n_envs=2, storage="memory")
    fill(buffer, [[6], [9]])
    frames, rewards = buffer.sample_frames(32)
    assert frames.shape == (32, 3, 64, 64) and frames.dtype == np.uint8 and rewards.shape == (32,)


def test_sample_frames_in_windows_as_the_authors_ae_batches():
    """Frames as consecutive steps of world-model windows: runs of ``window`` steps of one episode, favouring
    its end as the windows do: of 101 steps the last 10 hold 0.15 of the frames, uniform frames 0.10)."""
    buffer = SequenceReplayBuffer(5000, OBS, ACT, storage="memory", seed=0)
    fill(buffer, [[100] * 4])
    frames, rewards = buffer.sample_frames(20_000, window=10)
    assert frames.shape == (20_000, 3, 64, 64) and rewards.shape == (20_000,)
    episode, step = frames[:, 0, 0, 0].reshape(2000, 10), frames[:, 0, 0, 1].reshape(2000, 10)
    assert (episode == episode[:, :1]).all() and (np.diff(step.astype(int), axis=1) == 1).all()
    late = (step >= 91).mean()
    uniform = (buffer.sample_frames(20_000)[0][:, 0, 0, 1] >= 91).mean()
    assert 0.13 < late < 0.17 and 0.08 < uniform < 0.12
    assert buffer.sample_frames(25, window=10)[0].shape[0] == 25  # a last window cut short


@pytest.mark.parametrize("storage", ["memory", "device"])
def test_memory_estimate_checked_before_allocation(storage):
    with pytest.raises(MemoryError, match="replay_storage='disk'"):
        SequenceReplayBuffer(10**9, OBS, ACT, storage=storage, device="cpu")


def test_disk_storage_round_trips(tmp_path):
    disk = SequenceReplayBuffer(500, OBS, ACT, storage="disk", directory=tmp_path / "replay", seed=3)
    memory = SequenceReplayBuffer(500, OBS, ACT, storage="memory", seed=3)
    assert disk.storage == "disk" and isinstance(disk.data["observation"], np.memmap)
    for buffer in (disk, memory):
        fill(buffer, [[20, 35]])
    a, b = disk.sample(6, 8), memory.sample(6, 8)
    for name in a._fields:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert (tmp_path / "replay" / "observation.npy").exists()


def test_save_and_load_including_the_unfinished_episode(tmp_path):
    buffer = SequenceReplayBuffer(600, OBS, ACT, n_envs=2, storage="memory", seed=4)  # not full
    fill(buffer, [[20, 200], [15, 200]])  # the second episodes are unfinished
    buffer.save(tmp_path / "saved")
    restored = SequenceReplayBuffer(600, OBS, ACT, n_envs=2, storage="disk", directory=tmp_path / "d", seed=9)
    assert buffer.count.max() < buffer.capacity
    restored.load(tmp_path / "saved")
    np.testing.assert_array_equal(restored.count, buffer.count)
    assert restored.episode_starts == buffer.episode_starts
    for name in buffer.data:
        np.testing.assert_array_equal(np.asarray(restored.data[name]), buffer.data[name])
    a, b = buffer.sample(5, 10), restored.sample(5, 10)  # the sampling generator is restored too
    np.testing.assert_array_equal(a.observation, b.observation)
    with pytest.raises(ValueError, match="does not match"):
        SequenceReplayBuffer(100, OBS, ACT, storage="memory").load(tmp_path / "saved")
    with pytest.raises(FileNotFoundError):
        buffer.load(tmp_path / "nothing")


def test_a_replay_loads_into_a_larger_capacity_only_where_it_never_wrapped(tmp_path):
    # A run resumed to a larger budget grows its replay; no row may move or be lost on the way.
    buffer = SequenceReplayBuffer(100, OBS, ACT, storage="memory", seed=1)
    fill(buffer, [[30, 30, 30]])  # 93 rows of 100: not wrapped
    buffer.save(tmp_path / "small")
    larger = SequenceReplayBuffer(250, OBS, ACT, storage="memory", seed=2)
    larger.load(tmp_path / "small")
    assert larger.capacity == 250 and larger.size() == buffer.size() == 93
    for name in buffer.data:
        np.testing.assert_array_equal(larger.data[name][:100], buffer.data[name])
    fill(larger, [[30, 30, 30]])  # 93 more rows: past the old capacity, nothing overwritten
    assert larger.size() == 186
    np.testing.assert_array_equal(larger.data["observation"][:93], buffer.data["observation"][:93])
    check_windows(larger.sample(16, 20))

    fill(buffer, [[30, 30]])  # 155 rows into 100: the oldest were overwritten, rows sit on a ring
    buffer.save(tmp_path / "wrapped")
    with pytest.raises(ValueError, match="never wrapped"):
        SequenceReplayBuffer(250, OBS, ACT, storage="memory").load(tmp_path / "wrapped")
    with pytest.raises(ValueError, match="capacity 50"):
        SequenceReplayBuffer(50, OBS, ACT, storage="memory").load(tmp_path / "small")


def test_own_temporary_disk_folder_is_removed_with_the_buffer(tmp_path):
    import gc

    buffer = SequenceReplayBuffer(100, OBS, ACT, storage="disk")
    folder = buffer.directory
    fill(buffer, [[5]])
    assert (folder / "observation.npy").exists()
    del buffer
    gc.collect()
    assert not folder.exists()
    kept = SequenceReplayBuffer(100, OBS, ACT, storage="disk", directory=tmp_path / "mine")
    del kept
    gc.collect()
    assert (tmp_path / "mine" / "observation.npy").exists()


def test_device_storage_samples_what_memory_storage_does(tmp_path):
    """``storage="device"`` keeps torch tensors on the device (here the CPU; a GPU in use)."""
    import torch

    device = SequenceReplayBuffer(400, OBS, ACT, n_envs=2, storage="device", device="cpu", seed=5)
    memory = SequenceReplayBuffer(400, OBS, ACT, n_envs=2, storage="memory", seed=5)
    for buffer in (device, memory):
        fill(buffer, [[20, 35, 200], [15, 200]])  # the ring (200 rows per env) wraps
    assert isinstance(device.data["observation"], torch.Tensor) and device.data["observation"].dtype == torch.uint8
    a, b = device.sample(8, 10), memory.sample(8, 10)
    for name in a._fields:
        assert isinstance(getattr(a, name), torch.Tensor)
        np.testing.assert_array_equal(getattr(a, name).numpy(), getattr(b, name))
    check_windows(SequenceBatch(*(x.numpy() for x in device.sample(16, 12))))
    memory.sample(16, 12)  # keep the two generators in step
    frames, rewards = device.sample_frames(5)
    np.testing.assert_array_equal(frames.numpy(), memory.sample_frames(5)[0])
    # It saves like any replay and loads into another storage.
    device.save(tmp_path / "replay")
    restored = SequenceReplayBuffer(400, OBS, ACT, n_envs=2, storage="memory", seed=0)
    restored.load(tmp_path / "replay")
    np.testing.assert_array_equal(restored.data["observation"], device.data["observation"].numpy())
    np.testing.assert_array_equal(restored.data["is_first"], device.data["is_first"].numpy())
