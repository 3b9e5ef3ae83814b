"""The representation probe: its measures, its cached replay of scripted episodes, and a tiny probe end to end."""

import json
import pathlib
import sys

import numpy as np
import pytest
import torch

from sb3_mwm.probe import (
    ProbeReplaySpec,
    build_probe_replay,
    embedding_spread,
    linear_readout,
    loss_split,
    run_probe,
    summarize_probe,
    token_drift,
    token_statistics,
)

ROOT = pathlib.Path(__file__).resolve().parents[1]
# 25-step episodes: two random (the prefill), then the scripted policy without noise and with noise 1.
SPEC = ProbeReplaySpec(
    task="reach", random_steps=40, noise_levels=(0.0, 1.0), episodes_per_level=1, heldout_per_level=1,
    heldout_random=1, episode_length=25,
)  # fmt: skip


def test_loss_split_adds_up_and_has_its_bounds():
    generator = torch.Generator().manual_seed(0)
    target = torch.randn(40, 5, 3, generator=generator) + 2.0
    prediction = 0.5 * target + torch.randn(40, 5, 3, generator=generator) + 1.0
    split = loss_split(prediction, target, scale=0.2)
    direct = 0.2 * float(((prediction.double() - target.double()) ** 2).sum((1, 2)).mean())
    assert split["loss"] == pytest.approx(direct, rel=1e-9)
    assert split["mean_error"] + split["residual"] == pytest.approx(direct, rel=1e-9)
    # The best frame-independent prediction (the mean target) removes the mean error and explains nothing.
    constant = target.mean(0, keepdim=True).expand_as(target)
    at_mean = loss_split(constant, target, scale=0.2)
    assert at_mean["mean_error"] == pytest.approx(0.0, abs=1e-9)
    assert at_mean["residual"] == pytest.approx(at_mean["target_variance"])
    assert at_mean["explained"] == pytest.approx(0.0, abs=1e-9)
    # A constant anywhere else explains nothing either: its whole excess is the mean error.
    assert loss_split(constant + 3.0, target, 0.2)["explained"] == pytest.approx(0.0, abs=1e-9)
    assert loss_split(target + 3.0, target, 0.2)["explained"] == pytest.approx(1.0)
    assert loss_split(target, target, 0.2)["loss"] == pytest.approx(0.0, abs=1e-12)


def test_token_statistics_count_only_what_varies_across_frames():
    generator = torch.Generator().manual_seed(1)
    base = torch.randn(1, 4, 8, generator=generator) * 10  # the same for every frame
    varying = torch.zeros(50, 4, 8)
    varying[:, :, 0] = torch.arange(50).float().view(50, 1) % 2  # one channel flips between 0 and 1
    stats = token_statistics(base + varying)
    assert stats["frame_variance"] == pytest.approx(0.25)  # Var of a fair 0/1 channel, summed over channels
    assert stats["mean_square"] > 50 * stats["frame_variance"]
    assert token_statistics(base.expand(50, -1, -1))["frame_variance"] == pytest.approx(0.0, abs=1e-12)
    assert token_drift(base, base + 0.5) == pytest.approx(8 * 0.25)
    # An embedding whose frames differ by less than bf16's rounding step at its magnitude reads below 1.
    flat = torch.full((64, 16), 100.0) + 0.01 * torch.randn(64, 16, generator=generator)
    assert (
        embedding_spread(flat)["bf16_steps"]
        < 1
        < embedding_spread(torch.randn(64, 16, generator=generator))["bf16_steps"]
    )


def test_linear_readout_scores_what_holds_across_episodes():
    rng = np.random.default_rng(0)
    weights = rng.normal(size=6)

    def episodes(count, carries=True):
        out = []
        for _ in range(count):
            features = rng.normal(size=(50, 6))
            reward = features @ weights + 0.1 * rng.normal(size=50)
            out.append((features, reward if carries else rng.normal(size=50)))
        return out

    linear = linear_readout(episodes(6), episodes(3))
    assert linear["r2"] > 0.95 and linear["r2_train"] > 0.95
    # Features that say nothing about the reward: fit in sample a little, nothing held out.
    noise = linear_readout(episodes(6, carries=False), episodes(3, carries=False))
    assert noise["r2"] < 0.1 and noise["r2_train"] > noise["r2"]
    # An episode-specific offset a head could memorise is not a readout that holds: the held-out R² is low.
    offsets = [(np.eye(6)[[i] * 50], np.full(50, float(i))) for i in range(6)]
    assert linear_readout(offsets[:4], offsets[4:])["r2"] < 0.5
    with pytest.raises(ValueError, match="at least 2 training episodes"):
        linear_readout(episodes(1), episodes(1))


@pytest.fixture(scope="module")
def replay(tmp_path_factory):
    return build_probe_replay(SPEC, tmp_path_factory.mktemp("cache"), verbose=False)


def test_probe_replay_is_recorded_once_with_its_episodes(replay, monkeypatch):
    episodes = json.loads((replay / "episodes.json").read_text())
    assert [e["noise"] for e in episodes["train"]] == [None, None, 0.0, 1.0]
    assert [e["noise"] for e in episodes["heldout"]] == [None, 0.0, 1.0]
    # The scripted policy's episodes collect more reward than random actions.
    random, scripted = episodes["train"][0]["return"], episodes["train"][2]["return"]
    assert scripted > 1.5 * random
    meta = json.loads((replay / "train" / "meta.json").read_text())
    assert meta["count"] == [4 * 26] and meta["episode_starts"] == [[0, 26, 52, 78]]
    # A second call reads the cache: no env is made.
    import gymnasium

    monkeypatch.setattr(gymnasium, "make", lambda *a, **k: pytest.fail("the cached replay was recorded again"))
    assert build_probe_replay(SPEC, replay.parent, verbose=False) == replay
    # Another spec is another folder.
    assert ProbeReplaySpec(task="reach", seed=1).key() != ProbeReplaySpec(task="reach").key()
    with pytest.raises(ValueError, match="no scripted policy"):
        build_probe_replay(ProbeReplaySpec(task="not-a-task"), replay.parent)


def test_replays_with_their_own_heldout_seed_share_the_heldout_episodes(tmp_path):
    import dataclasses

    small = dataclasses.replace(SPEC, noise_levels=(1.0,), heldout_per_level=0, heldout_random=1, heldout_seed=7)
    larger = dataclasses.replace(small, episodes_per_level=2)
    actions = []
    for spec in (small, larger, dataclasses.replace(small, heldout_seed=8)):
        folder = build_probe_replay(spec, tmp_path, verbose=False)
        actions.append(np.load(folder / "heldout" / "action.npy"))
    assert np.array_equal(actions[0], actions[1]) and not np.array_equal(actions[0], actions[2])
    # Without a held-out seed the key, and so every cached replay, stays as it was.
    assert dataclasses.replace(SPEC, heldout_seed=None).key() == SPEC.key() != small.key()


def _finite(value) -> bool:
    return value is None or np.isfinite(value)


def test_mwm_probe_frozen_and_training_start_alike_and_the_frozen_tokens_stay(replay):
    result = run_probe(replay, "mwm", "tiny", ae_updates=10, wm_updates=8, log_every=4, verbose=False)
    ae = result["ae"]["log"]
    assert [entry["updates"] for entry in ae] == [0, 4, 8, 10]
    assert [entry["frames_seen"] for entry in ae] == [0, 4 * 64, 8 * 64, 10 * 64]
    assert all(entry["frame_variance"] > 0 and entry["drift_per_1000"] > 0 for entry in ae[1:])
    frozen, training = result["world_model"]["frozen"], result["world_model"]["training"]
    # Both world models start from the same weights on the same AE.
    assert frozen["log"][0] == training["log"][0]
    # The world model's updates never move the AE (its inputs are detached); the AE's own updates do.
    assert all(entry["drift_per_1000"] == 0 for entry in frozen["log"][1:])
    assert all(entry["drift_per_1000"] > 0 for entry in training["log"][1:])
    assert "ae_pixel_loss" in training["log"][1] and "ae_pixel_loss" not in frozen["log"][1]
    for run in (frozen, training):
        assert [entry["updates"] for entry in run["log"]] == [0, 4, 8]
        for entry in run["log"]:
            assert entry["mean_error"] + entry["residual"] == pytest.approx(entry["loss"])
        assert all(entry["kl"] >= 0 for entry in run["log"][1:])
        assert all(_finite(value) for value in run["final"].values())
    assert all(_finite(run["final"]["reward_r2_trained"]) for run in (frozen, training))
    for key in ("ae_reward_r2", "readout_r2_embedding", "readout_r2_latent"):
        assert frozen["final"][key] is not None and np.isfinite(frozen["final"][key])
    rows = summarize_probe(result, settle=4)
    assert set(rows) == {"frozen", "training"}
    assert rows["frozen"]["token_variance_start"] == ae[-1]["frame_variance"]
    assert rows["frozen"]["kl_after_settle"] == frozen["log"][-1]["kl"]  # only the log at 8 is after 4


def test_dreamerv2_probe_reads_pixels(replay):
    result = run_probe(replay, "dreamerv2", "tiny", wm_updates=4, log_every=2, verbose=False)
    assert result["ae"] is None and list(result["world_model"]) == ["pixels"]
    log = result["world_model"]["pixels"]["log"]
    # The pixel target's variance across frames is DreamerV2's ceiling: 0.5 x the summed pixel variance.
    assert log[0]["target_variance"] > 1.0 and log[-1]["kl"] >= 0
    final = result["world_model"]["pixels"]["final"]
    assert final["ae_reward_r2"] is None and np.isfinite(final["readout_r2_latent"])
    with pytest.raises(ValueError, match="Unknown algorithm 'ppo'"):
        run_probe(replay, "ppo", "tiny")


def test_probe_script_writes_records_and_skips_them(replay, tmp_path, capsys):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import representation_probe

    args = [
        "--tasks", "reach", "--variants", "mwm-free-nats-1", "dreamerv2", "--preset", "tiny", "--ae-updates", "4",
        "--wm-updates", "4", "--log-every", "2", "--settle", "2", "--modes", "frozen", "--cache", str(replay.parent),
        "--out", str(tmp_path),
    ]  # fmt: skip
    for field, value in (
        ("random_steps", 40),
        ("noise_levels", (0.0, 1.0)),
        ("episodes_per_level", 1),
        ("heldout_per_level", 1),
        ("heldout_random", 1),
        ("episode_length", 25),
    ):
        args += ["--replay-kwarg", f"{field}={value}"]
    representation_probe.main(args)
    records = sorted(path.name for path in (tmp_path / "records").glob("*.json"))
    # --ae-updates 4 changes MWM's AE-only budget (tiny: 100), not DreamerV2's: only MWM's row says so.
    mwm_name = "reach_mixed-1_mwm-free-nats-1+ae-updates=4_none.json"
    assert records == ["reach_mixed-1_dreamerv2_none.json", mwm_name]
    record = json.loads((tmp_path / "records" / mwm_name).read_text())
    assert record["overrides"] == {"free_bits": 1.0, "amp": "none"} and record["result"]["config"]["free_bits"] == 1.0
    assert record["variant"] == "mwm-free-nats-1+ae-updates=4" and record["base_variant"] == "mwm-free-nats-1"
    assert record["command"].startswith("python benchmarks/representation_probe.py --tasks reach")
    assert record["environment"]["cpu_model"] and record["replay"]["spec"]["episode_length"] == 25
    table = (tmp_path / "probe.md").read_text()
    assert "(probe.png)" in table and (tmp_path / "probe.png").stat().st_size > 1000
    assert "(probe_ae.png)" in table and (tmp_path / "probe_ae.png").stat().st_size > 1000  # MWM's AE-only start
    assert "| reach | mixed-1 | mwm-free-nats-1+ae-updates=4 | none | frozen |" in table
    assert "| reach | mixed-1 | dreamerv2 | none | pixels |" in table
    cpu = record["environment"]["cpu_model"]
    assert f"CPUs: A: {cpu}." in table and table.count(" (A) |") == 2
    for section in table.split("## "):  # the table of every record, then this code's rows over their draws
        header, rule, *rows = [line for line in section.splitlines() if line.startswith("|")]
        assert rows and all(line.count("|") == header.count("|") for line in (rule, *rows))
    capsys.readouterr()
    representation_probe.main(args)  # every record exists: nothing trains
    assert capsys.readouterr().out.count("recorded; skipped") == 2
    # -c KEY=VALUE: a config field on top of the variant's, in the row's name; a bad one stops before any run.
    extra = ["--variants", "mwm", "-c", "ae_batch_size=16", "-c", "ae_batch_from=frames"]
    representation_probe.main([*args, *extra])
    name = "reach_mixed-1_mwm+ae_batch_size=16+ae_batch_from=frames+ae-updates=4_none.json"
    record = json.loads((tmp_path / "records" / name).read_text())
    assert record["result"]["config"]["ae_batch_size"] == 16 and record["overrides"]["ae_batch_from"] == "frames"
    with pytest.raises(SystemExit, match="--config"):
        representation_probe.main([*args, "-c", "ae_batch_sise=16"])
    # Over draws: a second seed joins its row; a record whose config this code no longer resolves to is left out.
    seed1 = json.loads(json.dumps(record))
    seed1["settings"]["seed"], seed1["replay_kind"] = 1, "mixed-1-seed1"
    seed1["summary"]["frozen"]["reward_r2"] = 0.5
    stale = json.loads(json.dumps(record))
    stale["result"]["config"]["adam_eps_hat"] = not stale["result"]["config"]["adam_eps_hat"]
    assert representation_probe.runs_current_config(record) and not representation_probe.runs_current_config(stale)
    draws = representation_probe.draws_table([record, seed1, stale]).splitlines()[2:]
    r2 = record["summary"]["frozen"]["reward_r2"]
    assert len(draws) == 1 and f"| 0: {r2:.2f}, 1: 0.50 | {(r2 + 0.5) / 2:.2f} |" in draws[0]
    assert "over their draws" in (tmp_path / "probe.md").read_text()
    # Target explained against carrying: groups of 3+ rows over variants and draws, Pearson's r over their rows.
    rows = []
    for seed, (explained, r2) in enumerate([(0.2, 0.6), (0.5, 0.4), (0.9, 0.0)]):
        row = json.loads(json.dumps(record))
        row["replay_kind"] = "mixed-1" + (f"-seed{seed}" if seed else "")
        row["summary"]["frozen"].update(explained=explained, reward_r2=r2)
        rows.append(row)
    pattern = representation_probe.explained_vs_carrying([*rows, seed1]).splitlines()[2:]
    assert len(pattern) == 1 and pattern[0].startswith("| reach | mixed-1 | mwm | frozen | 4 |")
    assert representation_probe.explained_vs_carrying(rows[:2]) == ""  # 2 rows: no group, no section
    r = float(representation_probe.explained_vs_carrying(rows).split("|")[-2])
    assert r == pytest.approx(-0.99, abs=0.01)  # (0.2, 0.6), (0.5, 0.4), (0.9, 0.0)


def test_replay_kind_names_the_replay_by_its_scripted_episodes():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from representation_probe import replay_kind

    assert replay_kind(ProbeReplaySpec(task="door-lock")) == "mixed"
    assert replay_kind(ProbeReplaySpec(task="door-lock", episodes_per_level=0)) == "random"
    assert replay_kind(ProbeReplaySpec(task="door-lock", episodes_per_level=15)) == "mixed-15"
    assert replay_kind(ProbeReplaySpec(task="door-lock", episodes_per_level=15, heldout_seed=1)) == "mixed-15-heldout1"
    assert replay_kind(ProbeReplaySpec(task="door-lock", seed=1, heldout_seed=1)) == "mixed-heldout1-seed1"
    assert replay_kind(ProbeReplaySpec(task="door-lock", seed=2)) == "mixed-seed2"
