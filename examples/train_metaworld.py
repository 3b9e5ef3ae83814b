"""Train MWM on a Meta-World task from pixels, evaluate it, and save it.

On a CPU the defaults (tiny preset, 3 000 policy steps, fast rendering) finish in a few minutes. The
paper's run on a GPU:

    python examples/train_metaworld.py --preset metaworld --steps 1000000 --no-fast-render

(one timestep is one policy step = 2 env steps, so 1M steps is push's 2M-frame budget).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import gymnasium as gym
from stable_baselines3.common.evaluation import evaluate_policy

import sb3_mwm  # noqa: F401  (registers the MetaWorld*-v2 ids)
from sb3_mwm import MWM
from sb3_mwm.envs import metaworld_env_id


@dataclasses.dataclass
class Args:
    task: str = "push"
    """Meta-World task name (e.g. push, reach, drawer-close)."""
    steps: int = 3000
    """Policy steps to train for (each is 2 env steps)."""
    preset: str = "tiny"
    """Model preset: tiny (CPU demo) or metaworld (the paper's)."""
    fast_render: bool = True
    """Render without shadows and multisampling (5-8x faster on a CPU; not the paper's look)."""
    eval_episodes: int = 3
    """Evaluation episodes after training (deterministic actor)."""
    seed: int = 0
    device: str = "auto"
    tensorboard: str | None = None
    """TensorBoard log folder (off when not given)."""
    save: str = "mwm_metaworld"
    """Where the trained model is saved (.zip)."""


def parse_args() -> Args:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for field in dataclasses.fields(Args):
        flag = "--" + field.name.replace("_", "-")
        if field.type == "bool":
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=field.default)
        else:
            kind = int if field.type == "int" else str
            parser.add_argument(flag, type=kind, default=field.default)
    return Args(**vars(parser.parse_args()))


def main() -> None:
    args = parse_args()
    env_id = metaworld_env_id(args.task)
    env = gym.make(env_id, fast_render=args.fast_render)
    model = MWM(
        env, preset=args.preset, seed=args.seed, device=args.device, tensorboard_log=args.tensorboard, verbose=0
    )
    print(f"MWM ({args.preset} preset) on {env_id} for {args.steps} policy steps on {model.device}")

    start = time.time()
    model.learn(args.steps, progress_bar=True)
    print(f"Trained in {time.time() - start:.0f} s")

    eval_env = gym.make(env_id, fast_render=args.fast_render)
    successes = []
    mean_return, _ = evaluate_policy(
        model,
        eval_env,
        n_eval_episodes=args.eval_episodes,
        deterministic=True,
        warn=False,
        callback=lambda local, _: local["done"] and successes.append(local["info"].get("is_success", False)),
    )
    success_rate = sum(successes) / max(len(successes), 1)
    print(f"Evaluation over {args.eval_episodes} episodes: return {mean_return:.1f}, success rate {success_rate:.2f}")

    model.save(args.save)
    print(f"Saved to {args.save}.zip; reload with MWM.load({args.save!r}, env=gym.make({env_id!r}))")
    env.close()
    eval_env.close()


if __name__ == "__main__":
    main()
