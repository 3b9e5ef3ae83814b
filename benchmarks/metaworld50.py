"""The paper's 50-task Meta-World table for our MWM (or DreamerV2), next to the authors' numbers.

    python benchmarks/metaworld50.py --reference-only          # the paper's own numbers (81.7 % vs 67.9 %)
    python benchmarks/metaworld50.py --device cuda --workers 4  # 50 tasks x 5 seeds at the paper's budgets
    python benchmarks/metaworld50.py --tasks reach push --seeds 0 --budget-scale 0.01 --preset tiny
    python benchmarks/metaworld50.py --launcher ray --ray-address auto --device cuda
    python benchmarks/metaworld50.py --summary-only --out benchmarks/results/learning_cpu   # tables from results
    python benchmarks/metaworld50.py --summary-only --collect RUNS --out benchmarks/results/fair_cpu   # from RUNS/runs

Each (task, seed) run trains for the paper's budget (500K / 1M / 2M / 3M env steps), evaluates every
20K env steps with 10 deterministic episodes (success = success at any step), checkpoints, and resumes
when restarted; finished runs are skipped. Output in --out: runs/<algo>_<task>_seed<k>/result.json in
the reference file's schema, summary.csv, summary.md and curves.png.
"""

from __future__ import annotations

import argparse
import json
import pathlib

from sb3_mwm.benchmarking import (
    add_metaworld_arguments,
    add_run_arguments,
    budget_groups,
    collect_runs,
    command_line,
    headline,
    load_reference,
    metaworld_run_fields,
    metaworld_specs,
    per_task_scores,
    run_and_summarize,
    summarize,
)
from sb3_mwm.envs import METAWORLD_TASKS


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", choices=["mwm", "dreamerv2"], default="mwm")
    parser.add_argument("--tasks", nargs="+", default=list(METAWORLD_TASKS), help="task names, e.g. push reach")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    add_run_arguments(parser, preset="metaworld", out="benchmarks/out/metaworld50")
    add_metaworld_arguments(parser)
    parser.add_argument("--reference-only", action="store_true", help="aggregate the authors' curves; no training")
    parser.add_argument(
        "--summary-only", action="store_true", help="summarise the runs/*/result.json already in --out; no training"
    )
    parser.add_argument(
        "--collect",
        metavar="FOLDER",
        help="with --summary-only: first copy FOLDER/runs/*/result.json and each run's merged training log "
        "(training_log.csv) into --out/runs",
    )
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
    if args.summary_only:
        if args.collect:
            print(f"Collected {len(collect_runs(args.collect, args.out))} runs from {args.collect}/runs")
        results = [json.loads(path.read_text()) for path in sorted(pathlib.Path(args.out).glob("runs/*/result.json"))]
        if not results:
            raise SystemExit(f"no runs/*/result.json under {args.out}")
        print(summarize(results, args.out))
        return
    try:
        specs = metaworld_specs(
            args.tasks,
            args.seeds,
            args.budget_scale,
            algo=args.algo,
            command=command_line("benchmarks/metaworld50.py", argv),
            **metaworld_run_fields(args),
        )
    except (TypeError, ValueError) as error:  # an unknown task, a bad --config option
        raise SystemExit(str(error)) from error
    print(f"{len(specs)} runs ({len(args.tasks)} tasks x {len(args.seeds)} seeds), {args.algo}, preset {args.preset}")
    print(run_and_summarize(specs, args))
    print(f"Wrote {args.out}/summary.csv, summary.md and curves.png")


if __name__ == "__main__":
    main()
