"""The tiny preset of MWM and of DreamerV2 learns the pixel point-mass task, for two seeds each, within CI time.

MWM also learns it with bf16 autocast (one seed) where the CPU runs bf16 natively: mixed precision
must not cost the learning.
"""

import multiprocessing as mp
import os
import sys

import numpy as np

from sb3_mwm.common.precision import native_bf16

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS = 3000  # policy steps: 500 random, then 1 250 training iterations (train_freq 2)


def _train_and_evaluate(job: tuple[str, int, str]) -> tuple[float, float]:
    algo_name, seed, amp = job
    sys.path.insert(0, ROOT)
    import torch

    torch.set_num_threads(1)  # the two seeds run side by side on two cores
    from stable_baselines3.common.evaluation import evaluate_policy

    import sb3_mwm
    from tests.pointmass import PixelPointMass

    model = getattr(sb3_mwm, algo_name)(PixelPointMass(), preset="tiny", seed=seed, amp=amp)
    model.learn(STEPS)
    learned, _ = evaluate_policy(model, PixelPointMass(), n_eval_episodes=10, deterministic=True, warn=False)
    env, rng, returns = PixelPointMass(), np.random.default_rng(seed), []
    for episode in range(10):
        env.reset(seed=1000 + episode)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 2))
            total, done = total + reward, terminated or truncated
        returns.append(total)
    return float(learned), float(np.mean(returns))


def test_tiny_presets_learn_the_pixel_point_mass_for_two_seeds():
    jobs = [(algo, seed, "none") for algo in ("MWM", "DreamerV2") for seed in (0, 1)]
    if native_bf16("cpu"):  # where bf16 is emulated (AVX2 only) one tiny run takes over 35 minutes
        jobs.insert(0, ("MWM", 0, "bf16"))
    with mp.get_context("spawn").Pool(2) as pool:
        results = pool.map(_train_and_evaluate, jobs, chunksize=1)
    failures = []
    for (algo, seed, amp), (learned, random) in zip(jobs, results):
        # Returns are minus the distance to the goal summed over 50 steps: random ~ -35, perfect ~ -5.
        if not learned > 0.6 * random:
            failures.append(f"{algo} seed {seed} amp {amp}: learned {learned:.1f} vs random {random:.1f}")
    assert not failures, failures
