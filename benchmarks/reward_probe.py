"""Would the world model fit its own rewards with other loss weights? An offline probe of a finished run.

    python benchmarks/reward_probe.py RUN --out FILE.json [-c reward_scale=10] [--updates 300] [--every 100]

RUN is a benchmark run folder holding ``checkpoint.zip`` and ``replay/`` (``--keep-replay``). The probe
continues the run's world model alone (no AE, actor or critic update) from its checkpoint, on batches of
its kept replay, for ``--updates`` updates with the ``--config`` changes (e.g. a loss weight:
``reward_scale``, ``reconstruction_scale``, ``kl_scale``), and reads the reward fit of
``benchmarks/diagnose.py`` (filtering R² raw and in symlog space, the error on the top tenth of rewards,
open-loop R², KL) on the replay's last ``--episodes`` episodes before the first update and every
``--every`` updates. Run it once with no change as the control: the difference between the two is what
the weights change. Nothing is written back to the run. The episodes read are in the replay it trains
on: this measures what the model can fit, not what it generalises to.
"""

from __future__ import annotations

import argparse
import pathlib
import time

import numpy as np
import torch

from sb3_mwm.benchmarking import provenance, write_record
from sb3_mwm.common.buffers import SequenceReplayBuffer
from sb3_mwm.common.config import parse_overrides
from sb3_mwm.diagnostics import load_run_model, replay_episodes, world_model_diagnostics

WORLD_MODEL_FIELDS = ("reward_scale", "reconstruction_scale", "discount_scale", "kl_scale", "kl_balance", "free_bits")
"""Config fields the probe may change: the world model's loss terms (its networks stay the checkpoint's)."""


def reward_fit(policy, episodes: list[dict]) -> dict:
    """The reward measures of :func:`world_model_diagnostics` (and the KL) on ``episodes``."""
    measured = world_model_diagnostics(policy, episodes)
    keys = ("reward_r2", "reward_r2_symlog", "reward_top", "reward_bias_top", "reward_mae", "kl")
    filtering, loop = measured["filtering"], measured["open_loop"]
    steps = (0, 4, len(loop["reward_r2"]) - 1)
    return {
        **{key: filtering[key] for key in keys},
        "target_explained_overall": filtering["target_explained_overall"],
        "open_loop_reward_r2": {f"h{h + 1}": loop["reward_r2"][h] for h in steps},
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", help="run folder with checkpoint.zip and replay/")
    parser.add_argument("--out", required=True, help="JSON file to write")
    parser.add_argument(
        "--config", "-c", action="append", default=[], metavar="KEY=VALUE", help="; ".join(WORLD_MODEL_FIELDS)
    )
    parser.add_argument("--updates", type=int, default=300)
    parser.add_argument("--every", type=int, default=100, help="updates between measurements")
    parser.add_argument("--episodes", type=int, default=20, help="the replay's last episodes, measured")
    parser.add_argument("--seed", type=int, default=0, help="replay sampling and the posterior samples")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    try:
        changes = parse_overrides(args.config)
    except ValueError as error:
        raise SystemExit(str(error)) from error
    other = sorted(set(changes) - set(WORLD_MODEL_FIELDS))
    if other:
        raise SystemExit(f"--config may change {list(WORLD_MODEL_FIELDS)} only, got {other}")
    if args.updates < 1 or args.every < 1:
        raise SystemExit(f"--updates and --every must be >= 1, got {args.updates}, {args.every}")
    folder = pathlib.Path(args.run)
    if not (folder / "replay" / "meta.json").exists():
        raise SystemExit(f"{folder} has no saved replay (replay/meta.json): run it with --keep-replay")
    torch.set_num_threads(args.threads)
    started = time.time()
    started_from = provenance("benchmarks/reward_probe.py", argv)
    try:
        model = load_run_model(folder)
    except (FileNotFoundError, ValueError) as error:
        raise SystemExit(str(error)) from error
    try:
        config = model.config.replace(**changes)
    except (TypeError, ValueError) as error:
        raise SystemExit(str(error)) from error
    model.config = model.policy.config = model.policy.world_model.config = config  # the loss reads its weights here
    # Its own in-memory buffer (not model.load_replay_buffer): the probe's seed, and never the run's disk storage.
    replay = SequenceReplayBuffer(
        model.buffer_size,
        model.observation_space,
        model.action_space,
        n_envs=model.n_envs,
        prioritize_ends=config.prioritize_ends,
        image_key=model.image_key,
        seed=args.seed,
    )
    replay.load(folder / "replay")
    episodes = replay_episodes(folder / "replay", args.episodes, "last")
    torch.manual_seed(args.seed)
    points = [{"updates": 0, "seconds": 0.0, **reward_fit(model.policy, episodes)}]
    print(points[-1], flush=True)
    losses: list[float] = []
    for update in range(1, args.updates + 1):
        model.policy.set_training_mode(True)
        batch = model._to_device(replay.sample(model.batch_size, config.batch_length)._asdict())
        _, metrics = model.policy.world_model_update(batch)
        losses.append(float(metrics["reward_loss"]))
        if update % args.every == 0 or update == args.updates:
            model.policy.set_training_mode(False)
            fit = reward_fit(model.policy, episodes)
            points.append(
                {
                    "updates": update,
                    "seconds": time.time() - started,
                    "batch_reward_loss": float(np.mean(losses)),
                    **fit,
                }
            )
            losses = []
            print(points[-1], flush=True)
    record = {
        **started_from,
        "run": folder.name,
        "run_policy_steps": int(model.num_timesteps),
        "changes": changes,
        "episodes": args.episodes,
        "seed": args.seed,
        "threads": args.threads,
        "seconds": time.time() - started,
        "points": points,
    }
    print(f"Wrote {write_record(args.out, record)}")
    return record


if __name__ == "__main__":
    main()
