"""Policy steps per second of the pixel envs with rendering: default vs fast visuals.

    MUJOCO_GL=egl python benchmarks/env_speed.py [--steps 200] [--out benchmarks/results]

Each measurement runs in its own process (Meta-World rendering is not safe with several envs in one
process). Prints a table and writes env_speed.json with the command, versions, CPU model and git commit.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import pathlib
import time

ENVS = ["MetaWorldPush-v2", "DMCWalkerWalk-v0"]


def measure(env_id: str, fast_render: bool, steps: int) -> float:
    """Policy steps/s over ``steps`` random steps (after one warm-up reset and step)."""
    import gymnasium as gym

    import sb3_mwm  # noqa: F401

    env = gym.make(env_id, fast_render=fast_render)
    env.reset(seed=0)
    env.step(env.action_space.sample())
    start = time.perf_counter()
    done_steps = 0
    while done_steps < steps:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        done_steps += 1
        if terminated or truncated:
            env.reset()
    rate = done_steps / (time.perf_counter() - start)
    env.close()
    return rate


def _worker(args):
    return measure(*args)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--out", default="benchmarks/results")
    args = parser.parse_args()
    rows = []
    context = mp.get_context("spawn")
    for env_id in ENVS:
        for fast in (False, True):
            with context.Pool(1) as pool:
                rate = pool.apply(_worker, ((env_id, fast, args.steps),))
            rows.append({"env": env_id, "visuals": "fast" if fast else "default", "policy_steps_per_s": round(rate, 1)})
            print(f"{env_id:<20} {rows[-1]['visuals']:<8} {rate:7.1f} policy steps/s")
    from sb3_mwm.benchmarking import provenance, write_record

    record = {**provenance("benchmarks/env_speed.py", None), "steps": args.steps, "results": rows}
    print(f"Wrote {write_record(pathlib.Path(args.out) / 'env_speed.json', record)}")


if __name__ == "__main__":
    main()
