"""Learning curves over the paper's, and the aggregate's."""

from __future__ import annotations

import itertools
from collections import defaultdict

import numpy as np

from sb3_mwm.benchmarking.reference import clip_reference, key_task, task_last_steps


def method_curve(runs: list[tuple[list[int], list[float]]]) -> dict[str, np.ndarray]:
    """One method's curve on one task from its runs' ``(steps, values)``: at every step any run reached, the
    mean, min and max over the runs that reached it and how many did (``runs``). A run still in progress
    does not cut its method's curve back to where it is; the plot marks the steps not every run reached."""
    by_step: dict[int, list[float]] = defaultdict(list)
    for steps, values in runs:
        for step, value in zip(steps, values):
            by_step[step].append(value)
    steps = np.array(sorted(by_step))
    values = [np.asarray(by_step[step], dtype=float) for step in steps]
    return {
        "steps": steps,
        "mean": np.array([v.mean() for v in values]),
        "low": np.array([v.min() for v in values]),
        "high": np.array([v.max() for v in values]),
        "runs": np.array([len(v) for v in values]),
    }


def plot_curves(results: list[dict], reference: list[dict], path, metric: str = "success_rates") -> list[str]:
    """One panel per task: our mean curve with the seeds' spread over the paper's MWM and DreamerV2; past
    the last step every run of a method reached, its curve (the mean of the runs that got there) is dotted.

    Returns the legend's labels: every curve drawn in any panel, each with one colour in all panels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({r["task"] for r in results})
    columns = min(5, len(tasks))
    rows = int(np.ceil(len(tasks) / columns))
    figure, axes = plt.subplots(rows, columns, figsize=(3.2 * columns, 2.6 * rows), squeeze=False)
    # One colour per method in every plot (the aggregate's too), the paper's curves dashed.
    styles = {"paper mwm": ("tab:green", "--"), "paper dreamerv2": ("tab:red", "--")}
    fixed = {"ours mwm": "tab:green", "ours dreamerv2": "tab:red"}  # ablation variants: the spare colours
    spare = itertools.cycle(["tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray"])
    for label in sorted({f"ours {r['method']}" for r in results if r.get(metric)}):
        styles[label] = (fixed.get(label) or next(spare), "-")
    # The paper's curves up to where ours end, by summarize's rule (a 50K-step CPU run is not drawn against
    # 500K steps; a task with no evaluation point yet gets no paper curve, as it gets no paper score).
    clipped = clip_reference(reference, task_last_steps(results))
    # Thousands for CPU-length runs (a 50K-step run reads 10-50 K, not 0.01-0.05 M).
    longest = max((step for r in results for step in r.get("steps", [])), default=0)
    scale, unit = (1e3, "K") if longest <= 200_000 else (1e6, "M")
    partial = False  # a dotted stretch drawn anywhere: the legend says what it means
    for ax, task in zip(axes.flat, tasks):
        curves = defaultdict(list)
        for r in results:
            if r["task"] == task and r.get(metric):
                curves[f"ours {r['method']}"].append((r["steps"], r[metric]))
        for r in clipped:
            if r["task"] == task and r["steps"]:
                curves[f"paper {r['method']}"].append((r["steps"], r[metric]))
        for label, runs in sorted(curves.items()):
            curve = method_curve(runs)
            steps = curve["steps"] / scale
            complete = int(np.flatnonzero(curve["runs"] == len(runs)).max(initial=-1)) + 1  # up to the last such step
            color, style = styles[label]
            ax.plot(steps[:complete], curve["mean"][:complete], style, color=color, label=label, linewidth=1.5)
            if complete < len(steps):  # from the last step every run reached on: fewer runs, dotted
                tail = slice(max(complete - 1, 0), None)
                ax.plot(steps[tail], curve["mean"][tail], ":", color=color, linewidth=1.5)
                partial = True
            if len(runs) > 1:
                ax.fill_between(steps, curve["low"], curve["high"], color=color, alpha=0.15)
        ax.set_title(key_task(task) if task.startswith("metaworld_") else task, fontsize=9)
        ax.set_xlabel(f"env steps ({unit})", fontsize=8)
        ax.set_ylabel("success rate" if metric == "success_rates" else "episode return", fontsize=8)
        if metric == "success_rates":
            ax.set_ylim(-0.05, 1.05)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(tasks) :]:
        ax.axis("off")
    legend = {}  # every panel's curves: a method run on some tasks only is in the legend too
    for ax in axes.flat:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            legend.setdefault(label, handle)
    if partial:
        legend["dotted: not every run there yet"] = matplotlib.lines.Line2D([], [], color="black", linestyle=":")
    labels = sorted(legend)
    figure.tight_layout()
    handles = [legend[label] for label in labels]
    figure.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=4, fontsize=8)
    figure.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(figure)
    return labels


def plot_aggregate(ours: dict, paper: dict | None, path) -> None:
    """IQM curves of each method with their 95 % CI bands, ours solid and the paper's dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"mwm": "tab:green", "dreamerv2": "tab:red"}
    spare = itertools.cycle(["tab:purple", "tab:brown", "tab:pink", "tab:olive"])
    figure, ax = plt.subplots(figsize=(4.6, 3.2))
    for label, agg, style in (("ours", ours, "-"), ("paper", paper, "--")):
        if not agg or not agg.get("steps"):
            continue
        steps = np.asarray(agg["steps"]) / 1e3
        for m, row in agg["methods"].items():
            colour = colours.get(m) or colours.setdefault(m, next(spare))
            ax.plot(steps, row["iqm"], style, color=colour, label=f"{label} {m}", marker="o", markersize=3)
            ci = np.asarray(row["iqm_ci"])
            ax.fill_between(steps, ci[:, 0], ci[:, 1], color=colour, alpha=0.12 if label == "ours" else 0.06)
    ax.set_xlabel("env steps (K)")
    ax.set_ylabel("IQM success rate")
    ax.set_ylim(-0.05, 1.05)
    ax.legend(fontsize=7)
    ax.set_title(f"{len(ours.get('tasks', []))} tasks, 95 % stratified bootstrap CIs", fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
