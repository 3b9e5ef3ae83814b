"""DeepMind Control from pixels: MWM (or DreamerV2) episode returns with the same machinery as metaworld50.py.

    python benchmarks/dmc.py --tasks WalkerWalk CheetahRun --seeds 0 1 2 3 4 --device cuda

Budgets: 500K env steps by default (--budget 1000000 for 1M); evaluation every 20K env steps with 5
episodes; resumable runs; summary.csv / summary.md / curves.png of returns in --out.
"""

from __future__ import annotations

import argparse

from sb3_mwm.benchmarking import RunLocked, RunSpec, add_run_arguments, check_overrides, run_all, summarize
from sb3_mwm.common.config import parse_overrides
from sb3_mwm.envs import DMC_TASKS


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", choices=["mwm", "dreamerv2"], default="mwm")
    parser.add_argument("--tasks", nargs="+", default=["WalkerWalk", "CheetahRun", "QuadrupedRun", "HopperHop"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--budget", type=int, default=500_000, help="env steps")
    add_run_arguments(parser, preset="dmc", out="benchmarks/out/dmc", eval_episodes=5)
    args = parser.parse_args(argv)
    unknown = sorted(set(args.tasks) - set(DMC_TASKS))
    if unknown:
        raise SystemExit(f"Unknown DMC task(s) {unknown}; known: {', '.join(DMC_TASKS)}")
    try:  # a bad --config option stops here, not in every worker
        overrides = parse_overrides(args.config)
        check_overrides(args.algo, args.preset, "DMCWalkerWalk-v0", overrides)
    except (TypeError, ValueError) as error:
        raise SystemExit(str(error)) from error
    specs = [
        RunSpec(
            env_id=f"DMC{task}-v0",
            task=f"DMC{task}-v0",
            seed=seed,
            algo=args.algo,
            budget=args.budget,
            preset=args.preset,
            device=args.device,
            out=args.out,
            eval_every=args.eval_every,
            first_eval=args.eval_every,
            eval_episodes=args.eval_episodes,
            eval_protocol=args.eval_protocol,
            overrides=overrides,
        )
        for task in args.tasks
        for seed in args.seeds
    ]
    try:
        results = run_all(specs, args.launcher, args.workers, args.ray_address, poll_seconds=args.poll)
    except RunLocked as error:  # another process runs one of them: nothing of it was touched
        raise SystemExit(str(error)) from error
    print(summarize([r for r in results if r], args.out, metric="returns", reference=[]))


if __name__ == "__main__":
    main()
