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


def _mean_return(env, seeds, act) -> float:
    """The mean return of ``act(obs, first) -> action`` over one episode per reset seed."""
    returns = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        total, done, first = 0.0, False, True
        while not done:
            obs, reward, terminated, truncated, _ = env.step(act(obs, first))
            total, done, first = total + reward, terminated or truncated, False
        returns.append(total)
    return float(np.mean(returns))


def _greedy_return(model, env) -> float:
    """The deterministic policy's mean return on the fixed episodes, its RSSM state carried along each."""
    state = [None]

    def act(obs, first):
        action, state[0] = model.predict(obs, None if first else state[0], deterministic=True)
        return action

    return _mean_return(env, EPISODE_SEEDS, act)


def _train_until_learned(job: tuple[str, int, str]) -> dict:
    algo_name, seed, amp = job
    sys.path.insert(0, ROOT)
    import torch

    torch.set_num_threads(1)  # the two seeds run side by side on two cores
    from stable_baselines3.common.callbacks import BaseCallback

    import sb3_mwm
    from tests.pointmass import PixelPointMass

    rng = np.random.default_rng(seed)
    random = _mean_return(PixelPointMass(), EPISODE_SEEDS, lambda obs, first: rng.uniform(-1, 1, 2))
    eval_env, checks = PixelPointMass(), {}

    def check(model, step: int) -> bool:
        with torch.random.fork_rng():  # evaluating draws nothing from the training's random stream
            checks[step] = _greedy_return(model, eval_env)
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
