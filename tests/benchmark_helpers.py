"""Shared by the benchmark machinery's tests: the smoke run's arguments and a tiny reach run."""

import os
import pathlib
import subprocess
import sys

from sb3_mwm.benchmarking import RunSpec

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "metaworld50.py"
# A minimal budget: 50-step episodes, evaluations at 300, 500, 700 and 900 env steps, 1 episode each.
SMOKE = [
    "--tasks", "reach", "--seeds", "0", "--preset", "tiny", "--fast-render", "--budget-scale", "0.0018",
    "--first-eval", "300", "--eval-every", "200", "--eval-episodes", "1", "--checkpoint-every", "1", "--poll", "1",
    "--env-kwarg", "episode_length=50", "-c", "learning_starts=100", "-c", "ae_init_updates=5",
    "-c", "train_every=5", "-c", "batch_length=8", "-c", "batch_size=4",
]  # fmt: skip


def run_smoke(out, *extra, **kwargs):
    env = {**os.environ, "MUJOCO_GL": "egl"}
    return subprocess.Popen([sys.executable, str(SCRIPT), *SMOKE, "--out", str(out), *extra], env=env, **kwargs)


def tiny_reach_spec(tmp_path, seed: int, **fields) -> RunSpec:
    """A run of two evaluation points (300 and 500 env steps) on 50-step reach episodes, tiny sizes."""
    overrides = {"learning_starts": 100, "ae_init_updates": 3, "train_every": 5, "batch_length": 8, "batch_size": 4}
    defaults = dict(
        env_id="MetaWorldReach-v2",
        task="metaworld_reach",
        preset="tiny",
        out=str(tmp_path),
        budget=500,
        first_eval=300,
        eval_every=200,
        eval_episodes=1,
        checkpoint_every=1,
        fast_render=True,
        env_kwargs={"episode_length": 50},
    )
    return RunSpec(seed=seed, **{**defaults, **fields, "overrides": {**overrides, **fields.get("overrides", {})}})
