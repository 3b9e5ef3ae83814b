"""The paper's 50-task Meta-World table for our MWM (or DreamerV2), next to the authors' numbers.

    python benchmarks/metaworld50.py --reference-only          # the paper's own numbers (81.7 % vs 67.9 %)
    python benchmarks/metaworld50.py --device cuda --workers 4  # 50 tasks x 5 seeds at the paper's budgets
    python benchmarks/metaworld50.py --tasks reach push --seeds 0 --budget-scale 0.01 --preset tiny
    python benchmarks/metaworld50.py --launcher ray --ray-address auto --device cuda

Each (task, seed) run trains for the paper's budget (500K / 1M / 2M / 3M env steps), evaluates every
20K env steps with 10 deterministic episodes (success = success at any step), checkpoints, and resumes
when restarted; finished runs are skipped. Output in --out: runs/<algo>_<task>_seed<k>/result.json in
the reference file's schema, summary.csv, summary.md and curves.png.
"""

from __future__ import annotations

import argparse

from sb3_mwm.benchmarking import (
    budget_groups,
    headline,
    load_reference,
    metaworld_specs,
    per_task_scores,
    run_all,
    summarize,
)
from sb3_mwm.common.config import parse_overrides
from sb3_mwm.envs import METAWORLD_TASKS


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", choices=["mwm", "dreamerv2"], default="mwm")
    parser.add_argument("--tasks", nargs="+", default=list(METAWORLD_TASKS), help="task names, e.g. push reach")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    parser.add_argument("--budget-scale", type=float, default=1.0, help="fraction of the paper's budgets")
    parser.add_argument("--preset", default="metaworld")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--out", default="benchmarks/out/metaworld50")
    parser.add_argument("--launcher", choices=["local", "ray"], default="local")
    parser.add_argument("--workers", type=int, default=1, help="local worker processes (one env each)")
    parser.add_argument("--ray-address", default=None)
    parser.add_argument("--eval-every", type=int, default=20_000, help="env steps between evaluations")
    parser.add_argument("--first-eval", type=int, default=10_000, help="env steps of the first evaluation")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--checkpoint-every", type=int, default=5, help="evaluation points between checkpoints")
    parser.add_argument("--fast-render", action="store_true", help="no shadows / multisampling (not the paper's look)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads per worker (0: default)")
    parser.add_argument("--config", "-c", action="append", default=[], metavar="KEY=VALUE", help="any MWMConfig field")
    parser.add_argument(
        "--env-kwarg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra env argument, e.g. episode_length=50 for quick checks (not the paper's protocol)",
    )
    parser.add_argument("--poll", type=float, default=30.0, help="seconds between progress lines")
    parser.add_argument("--reference-only", action="store_true", help="aggregate the authors' curves; no training")
    return parser.parse_args(argv)


def print_reference() -> None:
    scores = per_task_scores(load_reference())
    table = headline(scores)
    print("The authors' Meta-World results (mean over 50 tasks of each task's last five evaluation points,")
    print("averaged over five seeds):")
    groups = [label for label in table["mwm"] if label != "all"]
    print(f"{'method':<10} {'all':>7} " + " ".join(f"{g:>7}" for g in groups))
    for method in ("mwm", "dreamerv2"):
        row = table[method]
        print(f"{method:<10} {100 * row['all']:6.1f}% " + " ".join(f"{row[g]:7.3f}" for g in groups))
    sizes = {label: len(keys) for label, keys in zip(groups, budget_groups().values())}
    print("tasks per group: " + ", ".join(f"{g}: {n}" for g, n in sizes.items()))


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.reference_only:
        print_reference()
        return
    try:
        specs = metaworld_specs(
            args.tasks,
            args.seeds,
            args.budget_scale,
            algo=args.algo,
            preset=args.preset,
            device=args.device,
            out=args.out,
            eval_every=args.eval_every,
            first_eval=args.first_eval,
            eval_episodes=args.eval_episodes,
            checkpoint_every=args.checkpoint_every,
            fast_render=args.fast_render,
            threads=args.threads,
            overrides=parse_overrides(args.config),
            env_kwargs=parse_overrides(args.env_kwarg),
        )
    except ValueError as error:
        raise SystemExit(str(error)) from error
    print(f"{len(specs)} runs ({len(args.tasks)} tasks x {len(args.seeds)} seeds), {args.algo}, preset {args.preset}")
    results = run_all(specs, args.launcher, args.workers, args.ray_address, poll_seconds=args.poll)
    print(summarize([r for r in results if r], args.out))
    print(f"Wrote {args.out}/summary.csv, summary.md and curves.png")


if __name__ == "__main__":
    main()
