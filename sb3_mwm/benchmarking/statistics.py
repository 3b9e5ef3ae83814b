"""Aggregate statistics (Agarwal et al. 2021): IQM, mean, probability of improvement, bootstrap CIs, power."""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from sb3_mwm.benchmarking.reference import _budget_label, key_task

# --- aggregates with confidence intervals (Agarwal et al. 2021, rliable) ---
AGGREGATE_REPS = 50_000
"""Bootstrap resamples of the aggregate CIs (rliable's default)."""


def score_matrices(results: list[dict], metric: str = "success_rates") -> tuple[list[str], dict[int, dict]]:
    """The (runs, tasks) score matrices rliable takes, one per method at each evaluation step.

    Only what every method has enters: the tasks that all methods ran, the steps every one of those runs
    reached, and, per task, the seeds that every method ran (row i is the same seed for every method, so
    the methods meet paired evaluation episodes). Returns (tasks, {step: {method: (runs, tasks) array}}).
    """
    by_method: dict[str, dict[str, dict[int, dict[int, float]]]] = defaultdict(lambda: defaultdict(dict))
    for record in results:
        if record.get(metric):
            by_method[record["method"]][record["task"]][record["seed"]] = dict(zip(record["steps"], record[metric]))
    methods = sorted(by_method)
    if not methods:
        return [], {}
    tasks = sorted(set.intersection(*(set(by_method[m]) for m in methods)))
    seeds = {t: sorted(set.intersection(*(set(by_method[m][t]) for m in methods))) for t in tasks}
    tasks = [t for t in tasks if seeds[t]]
    if not tasks:
        return [], {}
    runs = min(len(seeds[t]) for t in tasks)  # rliable wants as many runs in every task
    rows = [(t, seeds[t][:runs]) for t in tasks]
    curves = [by_method[m][t][s] for m in methods for t, kept in rows for s in kept]
    steps = sorted(set.intersection(*(set(curve) for curve in curves)))
    matrices = {
        step: {
            m: np.array([[by_method[m][t][kept[i]][step] for t, kept in rows] for i in range(runs)]) for m in methods
        }
        for step in steps
    }
    return tasks, matrices


def iqm(scores: np.ndarray, axis=None) -> np.ndarray:
    """Interquartile mean: the mean of the middle 50 % of the scores (rliable's ``aggregate_iqm``, i.e.
    ``scipy.stats.trim_mean(scores, 0.25)``) over the last two axes flattened, or all with ``axis=None``."""
    flat = np.sort(scores.reshape(-1) if axis is None else scores.reshape(*scores.shape[:-2], -1), axis=-1)
    cut = int(0.25 * flat.shape[-1])
    return flat[..., cut : flat.shape[-1] - cut].mean(-1)


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) + P(X = Y) / 2 per task, averaged over tasks, for (..., runs, tasks) score arrays
    (rliable's ``probability_of_improvement``: the Mann-Whitney U statistic over all pairs of runs)."""
    greater = (x[..., :, None, :] > y[..., None, :, :]).mean((-3, -2))
    equal = (x[..., :, None, :] == y[..., None, :, :]).mean((-3, -2))
    return (greater + 0.5 * equal).mean(-1)


def stratified_resamples(scores: np.ndarray, reps: int, rng: np.random.Generator) -> np.ndarray:
    """``reps`` stratified bootstrap resamples of a (runs, tasks) matrix: runs drawn with replacement
    within each task (rliable's ``StratifiedBootstrap``) -> (reps, runs, tasks)."""
    runs, tasks = scores.shape
    index = rng.integers(0, runs, size=(reps, runs, tasks))
    return scores[index, np.arange(tasks)]


def _percentile_ci(samples: np.ndarray) -> list[float]:
    low, high = np.percentile(samples, [2.5, 97.5])
    return [float(low), float(high)]


def paired_permutation_test(x, y, exact_up_to: int = 20, draws: int = 200_000, seed: int = 0) -> float:
    """Two-sided p-value of the sign-flip permutation test of paired scores ``x[i]``, ``y[i]``: the share of
    the 2^n ways to swap the members of the pairs whose summed difference is at least as far from 0 as the
    one observed. Exact up to ``exact_up_to`` pairs, else from ``draws`` random swaps."""
    difference = np.asarray(x, np.float64) - np.asarray(y, np.float64)
    n = len(difference)
    if n == 0:
        return float("nan")
    if n <= exact_up_to:
        signs = 1 - 2 * ((np.arange(2**n)[:, None] >> np.arange(n)) & 1)  # every sign pattern, (2^n, n)
    else:
        signs = np.random.default_rng(seed).choice([-1, 1], size=(draws, n))
    observed = abs(difference.sum())
    return float(np.mean(np.abs(signs @ difference) >= observed - 1e-9))


def paired_scores(results: list[dict], step: int, first: str, second: str, metric: str = "success_rates"):
    """(first's, second's) scores at ``step`` on every (task, seed) that both methods have there, whatever
    the number of seeds per task: the pairs of the paired evaluation episodes."""
    scores: dict[tuple[str, str, int], float] = {}
    for record in results:
        if record.get(metric) and step in record["steps"]:
            scores[record["method"], record["task"], record["seed"]] = record[metric][record["steps"].index(step)]
    keys = sorted({(t, s) for m, t, s in scores if m == first} & {(t, s) for m, t, s in scores if m == second})
    return np.array([scores[first, t, s] for t, s in keys]), np.array([scores[second, t, s] for t, s in keys])


def aggregate(results: list[dict], metric: str = "success_rates", reps: int = AGGREGATE_REPS, seed: int = 0) -> dict:
    """Mean and IQM over all (task, seed) runs of each method at each evaluation step, and the probability
    of improvement of each method over each other, with 95 % stratified bootstrap percentile CIs (the
    estimators of rliable, Agarwal et al. 2021, and the paper's Figure 11; vectorised here, since rliable's
    own loop takes minutes per point). Over the tasks, steps and seeds every method has
    (:func:`score_matrices`); the two methods of a P(improvement) are resampled independently."""
    tasks, matrices = score_matrices(results, metric)
    out: dict = {"tasks": tasks, "steps": sorted(matrices), "reps": reps, "methods": {}, "improvement": {}}
    if not matrices:
        return out
    methods = sorted(next(iter(matrices.values())))
    out["runs_per_task"] = int(next(iter(matrices.values()))[methods[0]].shape[0])
    pairs = [(a, b) for a in methods for b in methods if a != b]
    for m in methods:
        out["methods"][m] = {"mean": [], "mean_ci": [], "iqm": [], "iqm_ci": []}
    for a, b in pairs:
        out["improvement"][f"{a} > {b}"] = {"value": [], "ci": []}
    for step in out["steps"]:
        scores = matrices[step]
        rng = np.random.default_rng(seed)
        resampled = {m: stratified_resamples(scores[m], reps, rng) for m in methods}
        for m in methods:
            row = out["methods"][m]
            row["mean"].append(float(scores[m].mean()))
            row["mean_ci"].append(_percentile_ci(resampled[m].mean((-2, -1))))
            row["iqm"].append(float(iqm(scores[m])))
            row["iqm_ci"].append(_percentile_ci(iqm(resampled[m], axis=-1)))
        for a, b in pairs:
            row = out["improvement"][f"{a} > {b}"]
            row["value"].append(float(probability_of_improvement(scores[a], scores[b])))
            row["ci"].append(_percentile_ci(probability_of_improvement(resampled[a], resampled[b])))
    # The exact paired test at the last step, over every (task, seed) pair (the bootstrap keeps as many
    # seeds in every task as the task with fewest has).
    out["paired"] = {}
    for a, b in pairs:
        x, y = paired_scores(results, out["steps"][-1], a, b, metric)
        out["paired"][f"{a} - {b}"] = {
            "pairs": len(x),
            "mean_difference": float((x - y).mean()) if len(x) else float("nan"),
            "p": paired_permutation_test(x, y),
        }
    return out


def paper_aggregate(reference: list[dict], tasks: list[str], steps: list[int], **kwargs) -> dict:
    """:func:`aggregate` of the authors' curves on ``tasks`` at those of ``steps`` the paper evaluates."""
    records = [r for r in reference if r["task"] in tasks]
    keep = set(steps)
    cut = [
        {
            **r,
            "steps": [s for s in r["steps"] if s in keep],
            "success_rates": [v for s, v in zip(r["steps"], r["success_rates"]) if s in keep],
        }
        for r in records
    ]
    return aggregate([r for r in cut if r["steps"]], **kwargs)


def subsample_power(
    reference: list[dict],
    tasks: list[str],
    step: int,
    seeds: int,
    draws: int = 300,
    reps: int = 2_000,
    seed: int = 0,
    first: str = "mwm",
    second: str = "dreamerv2",
) -> dict:
    """How often ``seeds`` runs per task resolve the reference's gap at ``step``: over ``draws`` draws of
    that many of its runs per task and method (without replacement), the share whose 95 % stratified
    bootstrap CI of P(first > second) lies above 0.5 ("ahead") or below it ("behind"). A design check:
    if the method reproduces the reference's effect, this is the chance a run of that design says so."""
    tasks_kept, matrices = score_matrices(
        [
            {**r, "steps": [step], "success_rates": [r["success_rates"][r["steps"].index(step)]]}
            for r in reference
            if r["task"] in tasks and r["method"] in (first, second) and step in r["steps"]
        ]
    )
    if step not in matrices or {first, second} - set(matrices[step]):
        raise ValueError(f"the reference has no {first} and {second} runs on {tasks} at step {step}")
    a, b = matrices[step][first], matrices[step][second]
    if seeds > a.shape[0]:
        raise ValueError(f"seeds={seeds} is more than the reference's {a.shape[0]} runs per task")
    rng = np.random.default_rng(seed)
    columns = np.arange(a.shape[1])
    ahead = behind = 0
    for _ in range(draws):
        picked = []
        for m in (a, b):  # `seeds` of the reference's runs in each task, without replacement
            rows = np.stack([rng.choice(m.shape[0], seeds, replace=False) for _ in columns], 1)
            picked.append(stratified_resamples(m[rows, columns], reps, rng))
        low, high = _percentile_ci(probability_of_improvement(*picked))
        ahead, behind = ahead + (low > 0.5), behind + (high < 0.5)
    return {
        "tasks": tasks_kept,
        "step": step,
        "seeds": seeds,
        "reference_runs_per_task": int(a.shape[0]),
        "draws": draws,
        "reps": reps,
        "improvement": f"{first} > {second}",
        "reference_value": float(probability_of_improvement(a, b)),
        "ahead": ahead / draws,
        "behind": behind / draws,
    }


def _ci_cell(value: float, interval: list[float]) -> str:
    return f"{value:.2f} [{interval[0]:.2f}, {interval[1]:.2f}]"


def aggregate_table(ours: dict, paper: dict | None = None) -> list[str]:
    """Markdown lines: IQM, mean and P(improvement) with 95 % CIs at each step, ours and the paper's."""
    if not ours.get("steps"):
        return ["No aggregate yet: no step that every method's runs reached on shared tasks and seeds."]
    lines = [
        f"Aggregates over {len(ours['tasks'])} task(s) × {ours['runs_per_task']} seed(s) per method "
        f"({', '.join(key_task(t) if t.startswith('metaworld_') else t for t in ours['tasks'])}): "
        f"point estimate [95 % stratified bootstrap CI, {ours['reps']:,} resamples] (rliable's estimators)"
        + (f"; {ours['selection']}." if ours.get("selection") else "."),
        "",
        "| env steps | source | "
        + " | ".join(
            [f"IQM {m}" for m in ours["methods"]]
            + [f"mean {m}" for m in ours["methods"]]
            + [f"P({k})" for k in ours["improvement"]]
        )
        + " |",
        "|" + "---|" * (2 + 2 * len(ours["methods"]) + len(ours["improvement"])),
    ]
    for label, agg in (("ours", ours), ("paper", paper)):
        if not agg or not agg.get("steps"):
            continue
        for i, step in enumerate(agg["steps"]):
            cells = [_budget_label(step), label]
            for name in ("iqm", "mean"):
                for m in ours["methods"]:
                    row = agg["methods"].get(m)
                    cells.append(_ci_cell(row[name][i], row[f"{name}_ci"][i]) if row else "—")
            for key in ours["improvement"]:
                row = agg["improvement"].get(key)
                cells.append(_ci_cell(row["value"][i], row["ci"][i]) if row else "—")
            lines.append("| " + " | ".join(cells) + " |")
    return lines


_METHOD_NAMES = {"mwm": "MWM", "dreamerv2": "DreamerV2"}


def aggregate_statement(ours: dict, paper: dict | None = None, first: str = "mwm", second: str = "dreamerv2") -> str:
    """The comparison at the last shared step in one sentence, ours then the paper's on the same tasks:
    each method's IQM and P(first > second) with their 95 % CIs, and which is ahead. A method is called
    ahead only where the CI of P(improvement) excludes 0.5 (Agarwal et al. 2021) and every task has three
    runs or more; otherwise the two are not separated, or not called (with one or two runs a task the
    bootstrap CIs are too narrow to trust). Ours also gets the exact paired sign-flip permutation test
    over every (task, seed) pair at that step. Empty where either method has no aggregate."""
    names = [_METHOD_NAMES.get(m, m) for m in (first, second)]

    def clause(agg: dict, with_pairs: bool) -> str:
        i, p = len(agg["steps"]) - 1, agg["improvement"][f"{first} > {second}"]
        a, b = (_ci_cell(agg["methods"][m]["iqm"][i], agg["methods"][m]["iqm_ci"][i]) for m in (first, second))
        low, high = p["ci"][i]
        if agg["runs_per_task"] < 3:
            verdict, because = "not called", f"{agg['runs_per_task']} run(s) per task: too few for its CI"
        else:
            verdict = f"{names[0]} ahead" if low > 0.5 else f"{names[1]} ahead" if high < 0.5 else "not separated"
            because = "its CI excludes 0.5" if verdict != "not separated" else "its CI includes 0.5"
        probability = _ci_cell(p["value"][i], p["ci"][i])
        text = (
            f"{names[0]} IQM {a} vs {names[1]} {b}, P({names[0]} > {names[1]}) = {probability}: {verdict} ({because})"
        )
        paired = (agg.get("paired") or {}).get(f"{first} - {second}") if with_pairs else None
        if paired and paired["pairs"]:
            text += (
                f"; over all {paired['pairs']} paired runs, {names[0]} - {names[1]} = "
                f"{paired['mean_difference']:+.2f}, exact sign-flip permutation test p = {paired['p']:.2f}"
            )
        return text

    def has_both(agg: dict | None) -> bool:
        return bool(agg and agg.get("steps")) and {first, second} <= set(agg["methods"])

    if not has_both(ours):
        return ""
    step = ours["steps"][-1]
    statement = (
        f"At {_budget_label(step)} env steps over {len(ours['tasks'])} task(s) × {ours['runs_per_task']} "
        f"seed(s): {clause(ours, True)}."
    )
    if has_both(paper) and paper["steps"][-1] == step:
        statement += f" The paper on the same tasks ({paper['runs_per_task']} seeds): {clause(paper, False)}."
    return statement
