"""The evaluation protocol: paired evaluation episodes, the training env's seeds, one evaluation."""

from __future__ import annotations

import numpy as np

# --- the evaluation protocol ---
EVAL_PROTOCOLS = {"authors": True, "mode": False}
"""Evaluation protocols by name -> whether the RSSM posterior is sampled (the actor takes its mode in both):
``"authors"`` is the authors' evaluation (``eval_state_mean: False``); ``"mode"`` is SB3's repeatable
``predict(deterministic=True)``."""
EVAL_SEED_BASE = 1_000_000
EVAL_SEED_STRIDE = 100_000
"""Evaluation episode seeds of run seed ``s`` lie in ``[BASE + s * STRIDE, BASE + (s + 1) * STRIDE)``."""


def eval_episode_seeds(run_seed: int, point: int, episodes: int) -> list[int]:
    """Reset seeds of the evaluation episodes at evaluation point ``point`` (0, 1, ...) of a run.

    They depend on the run's seed and the point only, never on the method: MWM and DreamerV2 at the same
    (seed, point) are evaluated on the same episodes (paired), two seeds never share one, and no episode
    repeats between the points of a run.
    """
    if run_seed < 0 or (point + 1) * episodes > EVAL_SEED_STRIDE:
        raise ValueError(f"no evaluation seeds for run seed {run_seed}, point {point}, {episodes} episodes")
    first = EVAL_SEED_BASE + run_seed * EVAL_SEED_STRIDE + point * episodes
    return list(range(first, first + episodes))


def resume_env_seed(run_seed: int, policy_steps: int) -> int:
    """Seed of the training env's first reset in a resumed segment (checkpoint at ``policy_steps``)."""
    return int(np.random.SeedSequence([run_seed, policy_steps, 0x5E5]).generate_state(1)[0] % 2**31)


def train_env_seed(run_seed: int, point: int) -> int:
    """Seed of the training env's reset after evaluation point ``point``: training goes on with a goal
    sequence of the run's own (an evaluation reseeds the env it runs on, which is the training env)."""
    return int(np.random.SeedSequence([run_seed, point, 0x7EA1]).generate_state(1)[0] % 2**31)


def _evaluate(model, env, seeds: list[int], protocol: str) -> tuple[float, float]:
    from sb3_mwm.common.visuals import rollout

    results = rollout(
        model,
        env,
        episodes=len(seeds),
        deterministic=True,
        seed=seeds[0],
        episode_seeds=seeds,
        sample_posterior=EVAL_PROTOCOLS[protocol],
    )
    return float(np.mean([r["success"] for r in results])), float(np.mean([r["return"] for r in results]))
