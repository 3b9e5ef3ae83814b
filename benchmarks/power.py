"""Is the fair comparison's design powered? How often 3 seeds per task resolve the paper's own gap.

    python benchmarks/power.py --json benchmarks/results/fair_cpu/power.json

Draws 3 of the authors' 5 runs per task and method many times, and counts the draws whose 95 % stratified
bootstrap CI of P(MWM > DreamerV2) excludes 0.5 (the aggregate statement's rule for "ahead"). If our `small`
agents reproduced the paper's effect, that share is the chance our 3-seed runs show it.
"""

from __future__ import annotations

import argparse
import time

from sb3_mwm.benchmarking import load_reference, provenance, subsample_power, task_key, write_record

FAIR_TASKS = ["plate-slide-back", "button-press-wall", "plate-slide-side", "window-open"]


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=FAIR_TASKS)
    parser.add_argument("--seeds", type=int, default=3, help="runs per task and method in the design")
    parser.add_argument("--steps", nargs="+", type=int, default=[30_000, 50_000], help="env steps of the points")
    parser.add_argument("--draws", type=int, default=300)
    parser.add_argument("--reps", type=int, default=2_000, help="bootstrap resamples per draw")
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args(argv)
    started = time.time()
    reference, tasks = load_reference(), [task_key(t) for t in args.tasks]
    results = [subsample_power(reference, tasks, step, args.seeds, args.draws, args.reps) for step in args.steps]
    print(f"{args.seeds} seeds per task of {', '.join(args.tasks)}, drawn from the paper's runs {args.draws} times:")
    print("| env steps | paper's P(MWM > DreamerV2) | draws whose CI is above 0.5 | below 0.5 |")
    print("|---|---|---|---|")
    for r in results:
        print(f"| {r['step'] // 1000}K | {r['reference_value']:.2f} | {r['ahead']:.0%} | {r['behind']:.0%} |")
    if args.json:
        record = {**provenance("benchmarks/power.py", argv), "seconds": time.time() - started, "results": results}
        write_record(args.json, record)
    return results


if __name__ == "__main__":
    main()
