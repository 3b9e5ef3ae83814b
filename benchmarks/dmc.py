"""DeepMind Control from pixels: MWM (or DreamerV2) episode returns with the same machinery as metaworld50.py.

    python benchmarks/dmc.py --tasks WalkerWalk CheetahRun --seeds 0 1 2 3 4 --device cuda

Budgets: 500K env steps by default (--budget 1000000 for 1M); evaluation every 20K env steps with 5
episodes; resumable runs; summary.csv / summary.md / curves.png of returns in --out.
"""

from __future__ import annotations

import argparse

from sb3_mwm.benchmarking import add_run_arguments, dmc_specs, run_and_summarize
from sb3_mwm.common.config import parse_overrides


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", choices=["mwm", "dreamerv2"], default="mwm")
    parser.add_argument("--tasks", nargs="+", default=["WalkerWalk", "CheetahRun", "QuadrupedRun", "HopperHop"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--budget", type=int, default=500_000, help="env steps")
    add_run_arguments(parser, preset="dmc", out="benchmarks/out/dmc", eval_episodes=5)
    args = parser.parse_args(argv)
    try:  # an unknown task or a bad --config option stops here, not in every worker
        specs = dmc_specs(
            args.tasks,
            args.seeds,
            args.budget,
            algo=args.algo,
            preset=args.preset,
            device=args.device,
            out=args.out,
            eval_every=args.eval_every,
            eval_episodes=args.eval_episodes,
            eval_protocol=args.eval_protocol,
            overrides=parse_overrides(args.config),
        )
    except (TypeError, ValueError) as error:
        raise SystemExit(str(error)) from error
    print(run_and_summarize(specs, args, metric="returns", reference=[]))


if __name__ == "__main__":
    main()
