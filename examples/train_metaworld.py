"""Train MWM on a Meta-World task from pixels, evaluate it next to a random policy, and save it.

The defaults (the CPU-sized ``small`` preset on window-close for 15 000 policy steps = 30K env steps,
fast rendering) are the README's Quickstart: see there for its measured time and result. The paper's run on a GPU:

    python examples/train_metaworld.py --task push --preset metaworld --steps 1000000 --no-fast-render

(one timestep is one policy step = 2 env steps, so 1M steps is push's 2M-frame budget).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import gymnasium as gym
import torch

import sb3_mwm  # noqa: F401  (registers the MetaWorld*-v2 ids)
from sb3_mwm import MWM
from sb3_mwm.common.callbacks import progress_arguments
from sb3_mwm.common.precision import device_name
from sb3_mwm.common.visuals import rollout
from sb3_mwm.envs import metaworld_env_id


@dataclasses.dataclass
class Args:
    task: str = "window-close"
    """Meta-World task name (e.g. window-close, push, reach, drawer-close)."""
    steps: int = 15_000
    """Policy steps to train for (each is 2 env steps; the first 5 000 are random exploration)."""
    preset: str = "small"
    """Model preset: small (CPU-sized), metaworld (the paper's) or tiny (tests)."""
    fast_render: bool = True
    """Render without shadows and multisampling (5-8x faster on a CPU; not the paper's look)."""
    eval_episodes: int = 10
    """Evaluation episodes after training (deterministic actor), and as many for a random policy."""
    seed: int = 0
    device: str = "auto"
    tensorboard: str | None = None
    """TensorBoard log folder (off when not given)."""
    save: str = "mwm_metaworld"
    """Where the trained model is saved (.zip)."""
    progress_interval: float = 60.0
    """Seconds between progress lines when the output is not a terminal (a progress bar on one)."""


def parse_args() -> Args:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for field in dataclasses.fields(Args):
        flag = "--" + field.name.replace("_", "-")
        if field.type == "bool":
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=field.default)
        else:
            kind = {"int": int, "float": float}.get(field.type, str)
            parser.add_argument(flag, type=kind, default=field.default)
    return Args(**vars(parser.parse_args()))


def random_policy(env: gym.Env, episodes: int, seed: int) -> tuple[float, float]:
    """Success rate and mean return of uniform random actions over the evaluation's episodes (same reset seeds)."""
    successes, total = 0, 0.0
    env.action_space.seed(seed)
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        done, success = False, False
        while not done:
            _, reward, terminated, truncated, info = env.step(env.action_space.sample())
            success = success or bool(info.get("success", False))
            total += float(reward)
            done = terminated or truncated
        successes += success
    return successes / max(episodes, 1), total / max(episodes, 1)


def main() -> None:
    args = parse_args()
    env_id = metaworld_env_id(args.task)
    env = gym.make(env_id, fast_render=args.fast_render)
    model = MWM(
        env, preset=args.preset, seed=args.seed, device=args.device, tensorboard_log=args.tensorboard, verbose=0
    )
    precision = "fp32" if model.policy.amp == "none" else model.policy.amp
    print(
        f"MWM ({args.preset} preset) on {env_id} for {args.steps} policy steps on {device_name(model.device)} "
        f"({model.device}, {precision}, {torch.get_num_threads()} threads)"
    )

    start = time.time()
    model.learn(args.steps, **progress_arguments(args.progress_interval))  # a bar on a terminal, else a line a minute
    print(f"Trained in {time.time() - start:.0f} s")

    # Evaluate on the training env itself: several Meta-World renderers in one process corrupt frames upstream.
    eval_env = model.env.envs[0].unwrapped
    results = rollout(model, eval_env, episodes=args.eval_episodes, deterministic=True, seed=10_000)
    success_rate = sum(r["success"] for r in results) / len(results)
    mean_return = sum(r["return"] for r in results) / len(results)
    random_rate, random_return = random_policy(eval_env, args.eval_episodes, seed=10_000)
    print(
        f"Evaluation over {args.eval_episodes} episodes: success rate {success_rate:.2f}, return {mean_return:.0f} "
        f"(a random policy on the same episodes: success rate {random_rate:.2f}, return {random_return:.0f})"
    )

    model.save(args.save)
    print(f"Saved to {args.save}.zip; reload with MWM.load({args.save!r}, env=gym.make({env_id!r}))")
    env.close()


if __name__ == "__main__":
    main()
