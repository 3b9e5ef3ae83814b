"""World-model diagnostics: episodes read back from a saved replay, and each measure lined up with its step."""

import contextlib
import types

import numpy as np
import pytest
import torch

from sb3_mwm.common.buffers import SequenceReplayBuffer
from sb3_mwm.diagnostics import (
    discounted_sums,
    load_run_model,
    replay_episodes,
    training_reward_stretches,
    world_model_diagnostics,
    world_model_loss_terms,
)
from sb3_mwm.dreamerv2.dreamerv2 import DREAMERV2_OVERRIDES
from sb3_mwm.dreamerv2.policies import DreamerV2Policy
from sb3_mwm.mwm.policies import MWMPolicy
from tests.helpers import ACTION_SPACE, OBS_SPACE, tiny_config


def reward_of(step):
    """Rewards that differ from step to step (0 on the first row, which no action led to)."""
    return np.where(step == 0, 0.0, (np.asarray(step) * 7 % 13) / 13.0 + 0.1)


def record(buffer, lengths, unfinished=0):
    """Episodes of the given lengths (then ``unfinished`` steps of one more) through ``add``, SB3-style.

    A frame's first pixel holds its episode, the second its step; action[0] is the step it leads to.
    """

    def frame(episode, step):
        out = np.zeros((1, 3, 64, 64), np.uint8)
        out[0, 0, 0, 0], out[0, 0, 0, 1] = episode, step
        return out

    for episode, length in enumerate([*lengths, unfinished]):
        for step in range(1, length + 1):
            done = step == length and episode < len(lengths)
            action = np.zeros((1, 4), np.float32)
            action[0, 0] = step
            reward = reward_of(np.array([step]))
            buffer.add(frame(episode, step - 1), frame(episode, step), action, reward, [done], [{}])


def test_replay_episodes_reads_complete_episodes_back(tmp_path):
    buffer = SequenceReplayBuffer(1_000, OBS_SPACE, ACTION_SPACE, storage="memory")
    record(buffer, [6, 8, 5, 7], unfinished=3)
    buffer.save(tmp_path / "replay")
    last = replay_episodes(tmp_path / "replay", 2)
    assert [len(e["reward"]) for e in last] == [6, 8]  # episodes 2 and 3 (T + 1 rows); not the unfinished one
    for episode, got in zip((2, 3), last):
        assert (got["observation"][:, 0, 0, 0] == episode).all()
        steps = got["observation"][:, 0, 0, 1].astype(int)
        assert (steps == np.arange(len(steps))).all()
        assert (got["action"][0] == 0).all() and (got["action"][1:, 0] == steps[1:]).all()
        np.testing.assert_allclose(got["reward"], reward_of(steps))
    spread = replay_episodes(tmp_path / "replay", 3, pick="spread")
    assert [e["observation"][0, 0, 0, 0] for e in spread] == [0, 2, 3]  # oldest to newest, evenly
    assert len(replay_episodes(tmp_path / "replay", 10)) == 4
    with pytest.raises(ValueError, match="pick"):
        replay_episodes(tmp_path / "replay", 2, pick="first")


def test_replay_episodes_skips_what_the_ring_overwrote(tmp_path):
    buffer = SequenceReplayBuffer(20, OBS_SPACE, ACTION_SPACE, storage="memory")
    record(buffer, [6, 6, 6, 6])  # 28 rows in a ring of 20: episode 0 and part of 1 overwritten
    buffer.save(tmp_path / "replay")
    episodes = replay_episodes(tmp_path / "replay", 10)
    assert [e["observation"][0, 0, 0, 0] for e in episodes] == [2, 3]
    assert all((e["observation"][:, 0, 0, 1] == np.arange(7)).all() for e in episodes)
    empty = SequenceReplayBuffer(20, OBS_SPACE, ACTION_SPACE, storage="memory")
    record(empty, [], unfinished=4)
    empty.save(tmp_path / "empty")
    with pytest.raises(ValueError, match="no complete episode"):
        replay_episodes(tmp_path / "empty", 2)


def test_reward_peaks_measured_apart_from_the_common_rewards():
    from sb3_mwm.common.distributions import symlog
    from sb3_mwm.diagnostics import _r2, _top_rewards

    def _symlog(x):
        return symlog(torch.from_numpy(x)).numpy()

    # Rare large rewards predicted at a quarter of their size: the raw R² says so, the symlog R² much less.
    true = np.array([0.1] * 90 + [10.0] * 10) + np.linspace(0, 0.05, 100)
    pred = np.where(true > 5, true / 4, true)
    assert _r2(pred, true) < 0.4 and _r2(_symlog(pred), _symlog(true)) > 0.6
    top = _top_rewards(pred, true)
    assert top["reward_top"] == pytest.approx(true[90:].mean()) and top["reward_bias_top"] == pytest.approx(
        -0.75 * true[90:].mean()
    )


def test_load_run_model_names_what_is_missing(tmp_path):
    with pytest.raises(FileNotFoundError, match="has no checkpoint.zip"):
        load_run_model(tmp_path)
    import zipfile

    with zipfile.ZipFile(tmp_path / "checkpoint.zip", "w") as archive:  # an SB3 zip of no model of ours
        archive.writestr("data", "{}")
    with pytest.raises(ValueError, match="is not an MWM or DreamerV2 model"):
        load_run_model(tmp_path)


def _training_log(returns: list[float], length: int = 10, window: int = 100) -> list[dict]:
    """Rows as SB3's CSV logger writes them: one after each episode, means over the last ``window``."""
    rows = [{"time/total_timesteps": "", "time/episodes": "", "rollout/ep_rew_mean": "", "rollout/ep_len_mean": ""}]
    for index in range(len(returns)):
        recent = returns[max(0, index + 1 - window) : index + 1]
        row = {
            "time/total_timesteps": str((index + 1) * length),
            "time/episodes": str(index + 1),
            "rollout/ep_rew_mean": str(sum(recent) / len(recent)),
            "rollout/ep_len_mean": str(float(length)),
        }
        if index % 2:  # the actor's imagined reward, normalised by the logged magnitude
            row.update({"train/imagined_reward": "0.5", "train/reward_magnitude": "4.0"})
        rows.append(row)
    return rows


def test_training_reward_stretches_recover_each_stretchs_reward():
    # 10-step episodes: returns 1 each for the first 4 (the first 40 steps), then 3, 5, ...
    returns = [1.0] * 4 + [3.0] * 4 + [5.0] * 4
    stretches = training_reward_stretches(_training_log(returns), every=40)
    assert [entry["end"] for entry in stretches] == [40, 80, 120]
    assert [entry["episodes"] for entry in stretches] == [4, 4, 4]
    assert [entry["reward_per_step"] for entry in stretches] == pytest.approx([0.1, 0.3, 0.5])
    assert [entry["imagined_reward"] for entry in stretches] == [2.0, 2.0, 2.0]
    # Past SB3's window the logged mean is a rolling one: those stretches read None, not a wrong number.
    late = training_reward_stretches(_training_log(returns, window=6), every=40, window=6)
    assert [entry["reward_per_step"] for entry in late] == pytest.approx([0.1, None, None])
    with pytest.raises(ValueError, match="rollout/ep_len_mean"):
        training_reward_stretches([{"time/total_timesteps": "1", "time/episodes": "1", "rollout/ep_rew_mean": "1"}], 40)
    with pytest.raises(ValueError, match="positive"):
        training_reward_stretches(_training_log(returns), every=0)


def test_world_model_loss_terms_average_the_logged_terms_in_range():
    rows = [{"time/total_timesteps": "5", "train/reconstruction_loss": "", "train/reward_loss": ""}]  # a rollout row
    for step, reconstruction, reward in ((10, 8.0, 0.4), (20, 4.0, 0.2), (30, 100.0, 9.0)):
        row = {
            "train/reconstruction_loss": str(reconstruction),
            "train/reward_loss": str(reward),
            "train/kl_loss": "1.5",
        }
        rows.append({"time/total_timesteps": str(step), **row})
    terms = world_model_loss_terms(rows, 10, 20)  # the last row lies outside
    assert terms["rows"] == 2
    assert (terms["reconstruction"], terms["reward"], terms["kl"]) == pytest.approx((6.0, 0.3, 1.5))
    assert terms["reward_share"] == pytest.approx(0.05)
    empty = world_model_loss_terms(rows, 40, 50)
    assert empty["rows"] == 0 and empty["reward"] is None and empty["reward_share"] is None
    with pytest.raises(ValueError, match="start"):
        world_model_loss_terms(rows, 20, 10)


def test_training_rewards_script_tabulates_each_run(tmp_path, monkeypatch):
    import csv
    import json
    import pathlib

    monkeypatch.syspath_prepend(str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
    import training_rewards

    rows = _training_log([1.0] * 4 + [3.0] * 4)
    committed, own = tmp_path / "mwm_a_seed0", tmp_path / "dreamerv2_a_seed0" / "logs" / "segment0"
    for path in (committed / "training_log.csv", own / "progress.csv"):  # a committed run and a run's own logs
        path.parent.mkdir(parents=True)
        with open(path, "w", newline="") as file:
            losses = {"train/reconstruction_loss": "10.0", "train/reward_loss": "0.5", "train/kl_loss": "2.0"}
            columns = [*rows[1], "train/imagined_reward", "train/reward_magnitude", *losses]
            writer = csv.DictWriter(file, fieldnames=columns)
            writer.writeheader()
            writer.writerows(rows[1:])  # SB3's rows all carry the step
            writer.writerow({"time/total_timesteps": "75", **losses})  # a training row in the last stretch
    out = tmp_path / "out" / "rewards.md"
    runs = training_rewards.main([str(committed), str(own.parents[1]), "--out", str(out), "--every", "40"])
    assert [entry["reward_per_step"] for entry in runs["dreamerv2_a_seed0"]] == pytest.approx([0.1, 0.3])
    assert "| mwm_a_seed0 | 0.1 / 0.3 | 2.0 / 2.0 |" in out.read_text()
    assert "| mwm_a_seed0 | 0-0K | 10.00 | 0.500 | 2.00 | 0.0500 |" in out.read_text()
    record = json.loads(out.with_suffix(".json").read_text())
    assert record["losses"]["dreamerv2_a_seed0"]["reward_share"] == pytest.approx(0.05)
    assert record["command"].startswith("python benchmarks/training_rewards.py") and record["cpu_model"]
    with pytest.raises(SystemExit, match="neither training_log.csv"):
        training_rewards.main([str(tmp_path / "out"), "--out", str(out)])


def test_discounted_sums():
    reward = np.array([[1.0, 2.0, 3.0, 4.0]])
    np.testing.assert_allclose(discounted_sums(reward, 0.5), [[1 + 1 + 0.75 + 0.5, 2 + 1.5 + 1, 3 + 2, 4]])
    np.testing.assert_allclose(discounted_sums(reward, 0.5, length=2), [[2, 3.5, 5, 4]])


class StepWorldModel:
    """A world model that knows the step it is at exactly: its feature is the step (read from the frame
    when observing, from the action when imagining), its decoder returns it, its reward head maps it to the
    step's reward. Every measure of it is perfect only where each prediction is lined up with its step."""

    def __init__(self, gamma, steps, shift=0):
        self.shift = shift
        self.encoder = lambda inputs: inputs
        self.decoder = lambda feature: feature
        self.rssm = self
        returns = discounted_sums(reward_of(np.arange(steps))[1:], gamma)
        self.returns = torch.as_tensor(np.append(returns, 0.0), dtype=torch.float32)

    def logits(self, t):
        return torch.zeros(*t.shape, 2, 3)

    def observe(self, embed, action, is_first):
        state = {"t": embed[..., 0], "logits": self.logits(embed[..., 0])}
        return state, dict(state)

    def imagine(self, action, state):
        t = action[..., 0] + self.shift
        return {"t": t, "logits": self.logits(t)}

    def feature(self, state):
        return state["t"][..., None]

    def reward(self, feature):
        return torch.as_tensor(reward_of(feature[..., 0].round().long().numpy()), dtype=torch.float32)


def step_policy(steps, shift=0):
    config = tiny_config(gamma=0.9)  # the value is compared where 1 / (1 - gamma) = 10 steps are left
    world_model = StepWorldModel(config.gamma, steps, shift)
    critic = lambda feature: world_model.returns[feature[..., 0].round().long()]  # noqa: E731
    return types.SimpleNamespace(
        config=config,
        device=torch.device("cpu"),
        world_model=world_model,
        actor_critic=types.SimpleNamespace(critic=critic),
        autocast=contextlib.nullcontext,
        model_inputs=lambda frames: (frames[..., 0, 0, 1:2].float(),) * 2,  # (B, T, 1): the step
    )


def step_episodes(tmp_path, lengths):
    buffer = SequenceReplayBuffer(1_000, OBS_SPACE, ACTION_SPACE, storage="memory")
    record(buffer, lengths)
    buffer.save(tmp_path / "replay")
    return replay_episodes(tmp_path / "replay", len(lengths))


def test_each_prediction_is_measured_against_its_own_step(tmp_path):
    episodes = step_episodes(tmp_path, [40, 40])
    out = world_model_diagnostics(step_policy(41), episodes, context=5, horizon=10, stride=3)
    assert out["steps"] == 82 and out["windows"] == 2 * len(range(0, 41 - 15 + 1, 3))
    filtering, open_loop = out["filtering"], out["open_loop"]
    for name in ("reward_r2", "reward_corr", "target_explained", "target_explained_overall", "value_corr"):
        assert filtering[name] == pytest.approx(1.0), name
    assert filtering["reward_mae"] == pytest.approx(0.0, abs=1e-6) and filtering["kl"] == pytest.approx(0.0)
    assert filtering["reward_r2_symlog"] == pytest.approx(1.0) and filtering["reward_bias_top"] == pytest.approx(0.0)
    rewards = reward_of(np.arange(1, 41))
    assert filtering["reward_top"] == pytest.approx(rewards[rewards >= np.quantile(rewards, 0.9)].mean())
    for name in ("reward_r2", "target_explained", "target_explained_overall"):
        assert len(open_loop[name]) == 10 and np.allclose(open_loop[name], 1.0), name
    assert open_loop["return_r2"] == pytest.approx(1.0) and open_loop["return_ratio"] == pytest.approx(1.0)
    # Imagination one step off: every open-loop measure says so, the filtering ones do not change.
    off = world_model_diagnostics(step_policy(41, shift=1), episodes, context=5, horizon=10, stride=3)
    assert off["filtering"]["reward_r2"] == pytest.approx(1.0)
    assert max(off["open_loop"]["reward_r2"]) < 0.5 and max(off["open_loop"]["target_explained"]) < 0.999
    assert off["open_loop"]["return_r2"] < 0.9


@pytest.mark.parametrize(
    "policy",
    [
        lambda: MWMPolicy(OBS_SPACE, ACTION_SPACE, config=tiny_config()),
        lambda: DreamerV2Policy(OBS_SPACE, ACTION_SPACE, config=tiny_config(**DREAMERV2_OVERRIDES)),
    ],
    ids=["mwm", "dreamerv2"],
)
def test_diagnostics_of_a_real_policy(tmp_path, policy):
    episodes = step_episodes(tmp_path, [24, 30])
    model = policy()
    out = world_model_diagnostics(model, episodes, context=3)
    assert out["horizon"] == 10 and out["steps"] == 25 + 31
    assert len(out["open_loop"]["reward_r2"]) == len(out["open_loop"]["target_explained"]) == 10
    values = [*out["filtering"].values(), *out["open_loop"]["reward_corr"], out["open_loop"]["return_corr"]]
    assert np.isfinite(values).all()
    assert out["filtering"]["kl"] >= 0
    if isinstance(model, MWMPolicy):  # the AE's own reward head, from single frames
        assert set(out["autoencoder"]) == {"reward_r2_masked", "reward_r2_unmasked"}
        assert np.isfinite(list(out["autoencoder"].values())).all()
    else:
        assert out["autoencoder"] is None
    with pytest.raises(ValueError, match="at least context \\+ horizon"):
        world_model_diagnostics(model, episodes, context=20)
