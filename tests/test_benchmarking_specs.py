"""The paper's numbers, evaluation schedule and seeds, run specs and script arguments."""

import dataclasses
import subprocess
import sys

import pytest

from sb3_mwm.benchmarking import RunSpec, budget_groups, headline, load_reference, per_task_scores, run_one
from tests.benchmark_helpers import ROOT, SCRIPT, tiny_reach_spec


def test_reference_aggregation_gives_the_papers_numbers():
    reference = load_reference()
    assert len(reference) == 500
    table = headline(per_task_scores(reference))
    assert round(100 * table["mwm"]["all"], 1) == 81.7 and round(100 * table["dreamerv2"]["all"], 1) == 67.9
    expected = {"500K": (0.961, 0.930), "1M": (0.664, 0.470), "2M": (0.679, 0.161), "3M": (0.513, 0.355)}
    for group, (mwm, dreamer) in expected.items():
        assert round(table["mwm"][group], 3) == mwm and round(table["dreamerv2"][group], 3) == dreamer
    assert [len(keys) for keys in budget_groups().values()] == [28, 11, 6, 5]


def test_reference_only_prints_the_headline():
    out = subprocess.run([sys.executable, str(SCRIPT), "--reference-only"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "81.7%" in out.stdout and "67.9%" in out.stdout and "0.679" in out.stdout


def test_eval_points_follow_the_papers_schedule():
    spec = RunSpec(env_id="MetaWorldReach-v2", task="metaworld_reach", seed=0, budget=500_000)
    points = spec.eval_points()
    assert len(points) == 25 and points[0] == 5_000 and points[-1] == 245_000  # 10K, 30K, ..., 490K env steps


def test_metaworld_specs_use_the_papers_budgets():
    from sb3_mwm.benchmarking import metaworld_specs

    specs = metaworld_specs(["push", "reach"], [0, 1], algo="dreamerv2", first_eval=10_000)
    assert [(s.task, s.seed, s.budget) for s in specs] == [
        ("metaworld_push", 0, 2_000_000),
        ("metaworld_push", 1, 2_000_000),
        ("metaworld_reach", 0, 500_000),
        ("metaworld_reach", 1, 500_000),
    ]
    assert specs[0].env_id == "MetaWorldPush-v2" and specs[0].name == "dreamerv2_metaworld_push_seed0"
    assert metaworld_specs(["reach"], [0], budget_scale=0.01)[0].budget == 10_000  # never below the first eval
    with pytest.raises(ValueError, match="Unknown Meta-World task"):
        metaworld_specs(["pusj"], [0])


def test_a_bad_config_option_stops_a_script_before_any_run_starts(tmp_path, monkeypatch):
    from sb3_mwm.benchmarking import check_overrides, metaworld_specs

    # Config fields and the algorithm's own arguments pass; unknown names and bad values are errors naming them.
    check_overrides("mwm", "small", "MetaWorldReach-v2", {"autoencoder_from": "m.zip", "batch_size": 8})
    with pytest.raises(ValueError, match=r"Unknown MWM option\(s\) \['bad_opt'\].*argument of MWM: .*autoencoder_from"):
        metaworld_specs(["reach"], [0], algo="mwm", preset="small", overrides={"bad_opt": 1})
    with pytest.raises(ValueError, match=r"\['autoencoder_from'\]"):  # MWM's argument, not DreamerV2's
        metaworld_specs(["reach"], [0], algo="dreamerv2", overrides={"autoencoder_from": "m.zip"})
    with pytest.raises(ValueError, match="batch_size must be >= 1"):
        metaworld_specs(["reach"], [0], overrides={"batch_size": 0})
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    import dmc
    import metaworld50

    common = ["--seeds", "0", "--preset", "tiny", "--out", str(tmp_path)]
    with pytest.raises(SystemExit, match="mask_ratio must be in"):
        metaworld50.main(["--tasks", "reach", *common, "-c", "mask_ratio=1.5"])
    with pytest.raises(SystemExit, match="horizon must be an integer"):
        dmc.main(["--tasks", "WalkerWalk", *common, "-c", "horizon=2.5"])
    assert not any(tmp_path.iterdir())  # no run started


def _protocol_spec(tmp_path, algo: str, seed: int) -> RunSpec:
    return tiny_reach_spec(tmp_path, seed, algo=algo, eval_episodes=2, overrides={"pretrain_updates": 2})


def test_runs_have_their_own_goal_sequences_and_methods_are_evaluated_on_paired_episodes(tmp_path, monkeypatch):
    import numpy as np

    from sb3_mwm.benchmarking import eval_episode_seeds, resume_env_seed, train_env_seed
    from sb3_mwm.common.config import MWMConfig
    from sb3_mwm.envs.metaworld import MetaWorldEnv

    resets: list[tuple[object, bytes]] = []  # (seed passed to reset, first frame) of every reset, in order
    reset = MetaWorldEnv.reset

    def recording_reset(self, *, seed=None, options=None):
        obs, info = reset(self, seed=seed, options=options)
        resets.append((seed, obs.tobytes()))
        return obs, info

    monkeypatch.setattr(MetaWorldEnv, "reset", recording_reset)
    logs, results = {}, {}
    for algo, seed in (("mwm", 0), ("dreamerv2", 0), ("mwm", 1)):
        resets.clear()
        spec = _protocol_spec(tmp_path, algo, seed)
        if seed == 1:  # stopped after its first point and resumed: the same protocol, a segment each
            first = run_one(spec, max_points=1)
            assert len(first["segments"]) == 1 and first["segments"][0]["policy_steps"] == 0
        results[algo, seed] = run_one(spec)
        logs[algo, seed] = list(resets)
    resumed = results["mwm", 1]
    assert [segment["policy_steps"] for segment in resumed["segments"]] == [0, 150]
    # Training after the first evaluation went on from the run's own seed: the post-evaluation seed, or in
    # the resumed run (stopped right after that evaluation) the resumed segment's seed.
    after = {key: result["train_env_seeds"][0] for key, result in results.items()}
    after["mwm", 1] = resume_env_seed(1, 150)
    assert resumed["segments"][1]["env_seed"] == after["mwm", 1]
    for key, result in results.items():
        seeds = [eval_episode_seeds(key[1], i, 2) for i in range(2)]
        assert result["evaluation"]["episode_seeds"] == seeds and result["evaluation"]["protocol"] == "authors"
        assert result["train_env_seeds"] == [train_env_seed(key[1], i) for i in range(2)]
        # Every evaluation episode was reset with its seed, and training went on from the run's own seed.
        seeded = [s for s, _ in logs[key] if s is not None]
        assert seeds[0][0] in seeded and seeds[1][1] in seeded and after[key] in seeded
    # Paired: both methods met the same evaluation episodes (same seeds, same first frames) at the same point.
    frames = {key: {s: f for s, f in log if s is not None} for key, log in logs.items()}
    for s in eval_episode_seeds(0, 0, 2) + eval_episode_seeds(0, 1, 2):
        assert frames["mwm", 0][s] == frames["dreamerv2", 0][s]
    # Two seeds share no evaluation episode, and after an evaluation their training goal sequences differ.
    assert not set(sum(results["mwm", 0]["evaluation"]["episode_seeds"], [])) & set(
        sum(results["mwm", 1]["evaluation"]["episode_seeds"], [])
    )

    def after_first_eval(key):  # first frames of the training episodes that follow the first evaluation
        log = logs[key]
        start = [s for s, _ in log].index(after[key])
        return [f for _, f in log[start : start + 3]]

    assert results["mwm", 0]["train_env_seeds"][0] != results["mwm", 1]["train_env_seeds"][0]
    assert after["mwm", 0] != after["mwm", 1]
    assert after_first_eval(("mwm", 0))[0] != after_first_eval(("mwm", 1))[0]
    # The record names every resolved config field, the code and machine of each segment.
    record = results["dreamerv2", 0]
    assert set(record["config"]) == {f.name for f in dataclasses.fields(MWMConfig)}
    assert record["config"]["pretrain_updates"] == 2 and record["config"]["reward_dist"] == "gaussian"
    assert record["config"]["batch_size"] == 4 and np.isclose(record["config"]["actor_lr"], 3e-4)
    assert len(record["segments"]) == 1 and {"git_commit", "git_dirty", "cpu_model", "amp", "policy_steps"} <= set(
        record["segments"][0]
    )
    assert "git_dirty" in record
