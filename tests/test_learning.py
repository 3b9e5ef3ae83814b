"""The tiny preset of MWM and of DreamerV2 learns the pixel point-mass task, for two seeds each, within CI time.

MWM also learns it with bf16 autocast (one seed) where the CPU runs bf16 natively: mixed precision
must not cost the learning.

A run passes when its greedy policy, evaluated every ``CHECK_EVERY`` policy steps from ``FIRST_CHECK``
and after its last update, beats the bar on ten fixed episodes (the random baseline's); it stops at
its first pass. The evaluations run on an env of their own under a forked torch RNG, so training is
update for update what it is without them: a run that never passes is judged on the same 3 000-step
policy as before the checks. On an Intel Xeon Skylake (fp32) DreamerV2 passed at 1 250 / 1 500 steps
and MWM at 2 250 / 2 250, and the test took 628 s instead of 1 162 s.
"""

import multiprocessing as mp
import os
import sys

import numpy as np

from sb3_mwm.common.precision import native_bf16

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS = 3000  # policy steps at most: 500 random, then up to 1 250 training iterations (train_freq 2)
FIRST_CHECK, CHECK_EVERY = 1000, 250
EPISODE_SEEDS = range(1000, 1010)
BAR = 0.6  # of the random policy's return: returns are minus the distance to the goal, random ~ -35, perfect ~ -5


def _random_return(env, seed: int) -> float:
    """The uniform random policy's mean return on the fixed episodes."""
    rng, returns = np.random.default_rng(seed), []
    for episode_seed in EPISODE_SEEDS:
        env.reset(seed=episode_seed)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 2))
            total, done = total + reward, terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


def _train_until_learned(job: tuple[str, int, str]) -> dict:
    algo_name, seed, amp = job
    sys.path.insert(0, ROOT)
    import torch

    torch.set_num_threads(1)  # the two seeds run side by side on two cores
    from stable_baselines3.common.callbacks import BaseCallback

    import sb3_mwm
    from sb3_mwm.common.visuals import rollout
    from tests.pointmass import PixelPointMass

    random = _random_return(PixelPointMass(), seed)
    eval_env, checks = PixelPointMass(), {}

    def check(model, step: int) -> bool:
        # The greedy policy on the fixed episodes (its RSSM state carried); rollout forks torch's generator,
        # so evaluating draws nothing from the training's random stream.
        episodes = rollout(model, eval_env, episodes=len(EPISODE_SEEDS), seed=EPISODE_SEEDS[0])
        checks[step] = float(np.mean([episode["return"] for episode in episodes]))
        return checks[step] > BAR * random

    class StopWhenLearned(BaseCallback):
        def _on_step(self) -> bool:
            step = self.num_timesteps
            due = FIRST_CHECK <= step < STEPS and (step - FIRST_CHECK) % CHECK_EVERY == 0
            return not (due and check(self.model, step))

    model = getattr(sb3_mwm, algo_name)(PixelPointMass(), preset="tiny", seed=seed, amp=amp)
    model.learn(STEPS, callback=StopWhenLearned())
    # Stopped at a pass, or else the last policy (after the last update) has its turn.
    learned = any(value > BAR * random for value in checks.values()) or check(model, STEPS)
    return {"learned": learned, "random": random, "checks": checks, "steps": model.num_timesteps}


def test_tiny_presets_learn_the_pixel_point_mass_for_two_seeds():
    jobs = [(algo, seed, "none") for algo in ("MWM", "DreamerV2") for seed in (0, 1)]
    if native_bf16("cpu"):  # where bf16 is emulated (AVX2 only) one tiny run takes over 35 minutes
        jobs.insert(0, ("MWM", 0, "bf16"))
    with mp.get_context("spawn").Pool(2) as pool:
        results = pool.map(_train_until_learned, jobs, chunksize=1)
    failures = [
        f"{algo} seed {seed} amp {amp}: greedy returns {result['checks']} vs random {result['random']:.1f}"
        for (algo, seed, amp), result in zip(jobs, results)
        if not result["learned"]
    ]
    for (algo, seed, amp), result in zip(jobs, results):
        print(f"{algo} seed {seed} amp {amp}: {result}")
    assert not failures, failures
