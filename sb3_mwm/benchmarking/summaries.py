"""Summaries of finished runs: the per-task tables next to the paper's, the aggregates, and the files they go to."""

from __future__ import annotations

import json
import os
import pathlib
from collections import defaultdict

import numpy as np

from sb3_mwm.benchmarking.plots import plot_aggregate, plot_curves
from sb3_mwm.benchmarking.records import _write_json
from sb3_mwm.benchmarking.reference import (
    FINAL_POINTS,
    _budget_label,
    budget_groups,
    clip_reference,
    key_task,
    load_reference,
    per_task_scores,
    task_last_steps,
)
from sb3_mwm.benchmarking.statistics import (
    AGGREGATE_REPS,
    aggregate,
    aggregate_statement,
    aggregate_table,
    paper_aggregate,
    score_matrices,
)


# --- summaries ---
def summarize(results: list[dict], out: str | os.PathLike, metric: str = "success_rates", reference=None) -> str:
    """Write summary.csv, summary.md and curves.png; return the Markdown table."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    reference = load_reference() if reference is None else reference
    ours = per_task_scores(results, metric)
    last_steps = task_last_steps(results)
    clipped = clip_reference(reference, last_steps)
    paper = per_task_scores(clipped, metric) if metric == "success_rates" else {}
    methods = sorted(ours)
    tasks = sorted({r["task"] for r in results})
    header = ["task", *(f"ours_{m}" for m in methods), "paper_mwm", "paper_dreamerv2"]
    rows = []
    for task in tasks:
        row = [task, *(ours[m].get(task, float("nan")) for m in methods)]
        row += [paper.get("mwm", {}).get(task, float("nan")), paper.get("dreamerv2", {}).get(task, float("nan"))]
        rows.append(row)
    # Means over tasks are taken over the tasks that every column has, so that a method run on fewer
    # tasks is not set against the others on a different set of tasks. A column with no value at all (the
    # paper's, for returns) is left out of that rule.
    filled = [i for i in range(1, len(header)) if any(not np.isnan(row[i]) for row in rows)]
    complete = {row[0] for row in rows if not any(np.isnan(row[i]) for i in filled)}

    def mean_row(label: str, keys: list[str]) -> list:
        kept = [row for row in rows if row[0] in keys and row[0] in complete]
        if len(kept) < len(keys):
            label += f" ({len(kept)} of {len(keys)} tasks: those with every column)"
        else:
            label += f" ({len(keys)} task{'s' if len(keys) != 1 else ''})"
        return [label] + [
            float(np.mean([row[1 + i] for row in kept])) if kept else float("nan") for i in range(len(header) - 1)
        ]

    groups = []
    if metric == "success_rates":
        for budget, keys in budget_groups().items():
            present = [k for k in keys if k in tasks]
            if present:
                groups.append(mean_row(f"group {_budget_label(budget)}", present))
    table_rows = rows + groups + [mean_row("all", tasks)]
    with open(out / "summary.csv", "w") as handle:
        handle.write(",".join(header) + "\n")
        for row in table_rows:
            handle.write(",".join([str(row[0])] + [f"{v:.4f}" for v in row[1:]]) + "\n")
    record = results[0] if results else {}
    short = sum(len(r["steps"]) for r in clipped) < sum(len(r["steps"]) for r in reference if r["task"] in last_steps)
    lines = [
        f"Final score: mean of each run's last {FINAL_POINTS} evaluation points, averaged over seeds "
        f"({'success rate' if metric == 'success_rates' else 'episode return'})."
        + (
            " Runs shorter than the paper's budget are set against the paper's curves cut at the runs' last step "
            "(its points up to there, the same metric), not against its full-budget score."
            if short
            else ""
        ),
        f"Ours: preset {_distinct(results, 'preset')}, device {_distinct(results, 'device_name')}, "
        f"commit {_commits(results)}, versions {json.dumps(record.get('versions', {}))}.",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    lines += [
        "| " + " | ".join([str(r[0])] + ["—" if np.isnan(v) else f"{v:.3f}" for v in r[1:]]) + " |" for r in table_rows
    ]
    lines += ["", *points_table(results, reference if metric == "success_rates" else [], metric)]
    if metric == "success_rates" and any(r.get("returns") for r in results):
        # Success stays 0 until a policy finishes the task; the return says whether it is getting closer.
        lines += ["", *points_table(results, [], "returns")]
    if metric == "success_rates":
        lines += ["", *write_aggregate(results, out, reference).splitlines()]
    markdown = "\n".join(lines) + "\n"
    (out / "summary.md").write_text(markdown)
    plot_curves(results, reference if metric == "success_rates" else [], out / "curves.png", metric)
    if metric == "success_rates" and results:
        write_results_page(results, out, reference)
    return markdown


def _span(values: list[int]) -> str:
    """``[0, 1, 2]`` -> ``"0-2"``, ``[0, 2]`` -> ``"0, 2"``."""
    values = sorted(set(values))
    if len(values) > 2 and values == list(range(values[0], values[-1] + 1)):
        return f"{values[0]}-{values[-1]}"
    return ", ".join(map(str, values))


def _evaluation_text(evaluation: dict, every: list[int]) -> str:
    """How the runs were evaluated, from a record's ``evaluation`` (older records lack it)."""
    period = f"every {_budget_label(every[0])} env steps" if every else "at the last step"
    if not evaluation:
        return f"evaluated {period} (protocol not recorded)"
    text = (
        f"{evaluation.get('episodes')} evaluation episodes {period} (protocol `{evaluation.get('protocol')}`: "
        f"posterior {evaluation.get('posterior')}, actor's {evaluation.get('actor')})"
    )
    return text + (", the same episodes for every method at a (seed, point)" if evaluation.get("episode_seeds") else "")


def write_results_page(results: list[dict], out, reference: list[dict] | None = None) -> str:
    """``README.md`` of a results folder, from its records alone: the setup in one paragraph, success at
    the last evaluation point per task and seed next to the paper's, the aggregate's sentence, the plots
    and the command that rebuilds it all. Returns the page."""
    out = pathlib.Path(out)
    reference = load_reference() if reference is None else reference
    methods = sorted({r["method"] for r in results}, key=lambda method: (method != "mwm", method))
    names = {"mwm": "MWM", "dreamerv2": "DreamerV2"}
    presets = _distinct(results, "preset")
    last = max(step for r in results for step in r["steps"])
    running = sum(1 for r in results if r.get("finished") is False)
    evaluation = results[0].get("evaluation") or {}
    every = sorted({b - a for r in results for a, b in zip(r["steps"], r["steps"][1:])})
    hardware = " / ".join(
        dict.fromkeys(
            f"{r.get('cpu_model') or r.get('device_name')} ({'fp32' if r.get('amp') == 'none' else r.get('amp')})"
            for r in results
        )
    )
    title = " and ".join(f"{names.get(m, m)} `{_distinct([r for r in results if r['method'] == m], 'preset')}`"
                         for m in methods)  # fmt: skip
    lines = [
        f"# Meta-World: {title}",
        "",
        f"Preset `{presets}`; {_budget_label(last)} env steps; seeds {_span([r['seed'] for r in results])} "
        f"({len(results)} run{'s' if len(results) != 1 else ''}{f', {running} in progress' if running else ''}); "
        f"{_evaluation_text(evaluation, every)}; commits "
        f"{_commits(results)}; {hardware}.",
        "",
        "Success at the last evaluation point, seed by seed (– where a run has not reached it), and the "
        "paper's mean over its 5 seeds there:",
        "",
        "| task | " + " | ".join(f"{names.get(m, m)}" for m in methods) + " | the paper, MWM / DreamerV2 |",
        "|---|" + "---|" * len(methods) + "---|",
    ]
    seeds = sorted({r["seed"] for r in results})
    for task in sorted({r["task"] for r in results}):
        cells = [key_task(task) if task.startswith("metaworld_") else task]
        for method in methods:
            runs = {r["seed"]: r for r in results if r["task"] == task and r["method"] == method}
            values = []
            for seed in seeds:
                run = runs.get(seed)
                values.append(f"{run['success_rates'][-1]:.1f}" if run and run["steps"][-1] == last else "–")
            cells.append(" / ".join(values))
        paper = []
        for method in ("mwm", "dreamerv2"):
            points = [r["success_rates"][r["steps"].index(last)] for r in reference
                      if r["task"] == task and r["method"] == method and last in r["steps"]]  # fmt: skip
            paper.append(f"{np.mean(points):.2f}" if points else "–")
        lines.append("| " + " | ".join([*cells, " / ".join(paper)]) + " |")
    statement = ""
    if (out / "aggregate.json").exists():
        statement = json.loads((out / "aggregate.json").read_text()).get("statement") or ""
    lines += [
        "",
        f"**Aggregate.** {statement}" if statement else "No aggregate yet (no task and seed every method ran).",
    ]
    if (out / "analysis.md").exists():
        lines += ["", "What the diagnostics show: [analysis.md](analysis.md)."]
    lines += ["", "![learning curves](curves.png)"]
    if (out / "aggregate.png").exists():
        lines += ["", "![aggregate](aggregate.png)"]
    rebuild = out.resolve().relative_to(pathlib.Path.cwd()) if out.resolve().is_relative_to(pathlib.Path.cwd()) else out
    lines += [
        "",
        "Every point, return and aggregate: [summary.md](summary.md), [aggregate.md](aggregate.md); each run's "
        "record (command, config, versions, hardware and commit per segment) and training log: `runs/`. "
        f"Rebuild this page: `python benchmarks/metaworld50.py --summary-only --out {rebuild}`.",
    ]
    page = "\n".join(lines) + "\n"
    (out / "README.md").write_text(page)
    return page


def _distinct(results: list[dict], key: str, chars: int | None = None) -> str:
    """The distinct values of ``key`` (each cut to ``chars``), in order of first appearance, joined by " / "."""
    return " / ".join(dict.fromkeys(str(r.get(key))[:chars] for r in results)) or "None"


def _commits(results: list[dict]) -> str:
    """The distinct commits (7 characters) the runs were trained on, every resumed segment's included, in
    order of first appearance, each marked where its work tree had uncommitted changes."""
    seen: dict[str, bool] = {}
    for record in results:
        for part in record.get("segments") or [record]:
            commit = str(part.get("git_commit"))[:7]
            seen[commit] = seen.get(commit, False) or bool(part.get("git_dirty"))
    return " / ".join(f"{c} (uncommitted changes)" if dirty else c for c, dirty in seen.items()) or "None"


def points_table(results: list[dict], reference: list[dict], metric: str = "success_rates") -> list[str]:
    """Markdown lines: each (task, method)'s mean over seeds at each evaluation point (the seeds' values in
    brackets), the paper's MWM and DreamerV2 at our last point, and each run's wall time and precision.
    Runs whose record says they are not finished are counted as running and their minutes read "so far".

    Runs far shorter than the paper's budgets (e.g. 50K env steps on a CPU) are read here, point by
    point, rather than with the paper's last-five-points metric.
    """
    by_key: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for record in results:
        if record.get(metric):
            by_key[record["task"], record["method"]].append(record)
    steps = sorted({step for runs in by_key.values() for r in runs for step in r["steps"]})
    shown = steps if len(steps) <= 10 else steps[-5:]
    digits = ".2f" if metric == "success_rates" else ".0f"  # rates in [0, 1]; returns in the hundreds
    header = ["task", "method", "seeds", *(_budget_label(step) for step in shown)]
    header += ["paper MWM", "paper DreamerV2", "minutes per run", "precision"]
    lines = [
        f"{'Success rate' if metric == 'success_rates' else 'Episode return'} at each evaluation point: mean over "
        "seeds (each seed's value); "
        + (
            "the paper's columns are its mean over seeds at our last point."
            if reference
            else "no paper columns for this metric."
        ),
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    for (task, method), runs in sorted(by_key.items()):
        runs = sorted(runs, key=lambda r: r["seed"])
        running = [r.get("finished") is False for r in runs]  # a run's record collected mid-run
        seed_count = f"{len(runs)} ({sum(running)} running)" if any(running) else str(len(runs))
        cells = [key_task(task) if task.startswith("metaworld_") else task, method, seed_count]
        for step in shown:
            values = [r[metric][r["steps"].index(step)] for r in runs if step in r["steps"]]
            seeds = " / ".join(f"{v:{digits}}" for v in values)
            cells.append(f"{np.mean(values):{digits}} ({seeds})" if values else "—")
        last = max(step for r in runs for step in r["steps"])
        for paper_method in ("mwm", "dreamerv2"):
            values = [
                r[metric][r["steps"].index(last)]
                for r in reference
                if r["task"] == task and r["method"] == paper_method and last in r["steps"]
            ]
            cells.append(f"{np.mean(values):{digits}}" if values else "—")
        cells.append(
            " / ".join(
                f"{r.get('seconds', float('nan')) / 60:.0f}" + (" so far" if unfinished else "")
                for r, unfinished in zip(runs, running)
            )
        )
        amps = [str(r.get("amp")) for r in runs]  # one value where the seeds agree, else per seed, as the minutes
        cells.append(amps[0] if len(set(amps)) == 1 else " / ".join(amps))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def aggregated_runs(results: list[dict]) -> tuple[list[dict], str]:
    """The runs an aggregate is taken over, and how they were chosen: the finished runs once every method
    has one on a shared (task, seed), so that a run still in progress does not cut every curve back to the
    points it has reached; until then every run so far (their shared points)."""
    finished = [r for r in results if r.get("finished")]
    if score_matrices(finished)[1]:
        left = len(results) - len(finished)
        return finished, "finished runs" + (f" ({left} in progress left out)" if left else "")
    return results, "runs so far (none finished on a task and seed that every method ran)"


def write_aggregate(results: list[dict], out, reference: list[dict] | None = None, reps: int = AGGREGATE_REPS) -> str:
    """aggregate.json, aggregate.md and aggregate.png for Meta-World success rates (the table and
    :func:`aggregate_statement`); returns the Markdown."""
    out = pathlib.Path(out)
    results, selection = aggregated_runs(results)
    ours = {**aggregate(results, reps=reps), "selection": selection}
    reference = load_reference() if reference is None else reference
    paper = paper_aggregate(reference, ours["tasks"], ours["steps"], reps=reps) if ours["steps"] else None
    statement = aggregate_statement(ours, paper)
    markdown = "\n".join(aggregate_table(ours, paper) + (["", statement] if statement else [])) + "\n"
    _write_json(out / "aggregate.json", {"ours": ours, "paper": paper, "statement": statement})
    (out / "aggregate.md").write_text(markdown)
    if ours["steps"]:
        plot_aggregate(ours, paper, out / "aggregate.png")
    return markdown
