"""The paper's metric on the authors' reference curves: per-task scores and the headline table."""

from __future__ import annotations

import json
import os
import pathlib
from collections import defaultdict
from collections.abc import Iterable

import numpy as np

REFERENCE_FILE = pathlib.Path(__file__).parents[1] / "data" / "mwm_metaworld_scores.json"
FINAL_POINTS = 5  # the paper's metric: mean of each run's last five evaluation points (last 100K env steps)


def load_reference(path: str | os.PathLike = REFERENCE_FILE) -> list[dict]:
    """The authors' per-(task, seed, method) learning curves."""
    return json.loads(pathlib.Path(path).read_text())


def task_key(task: str) -> str:
    """``"peg-insert-side"`` -> the reference file's ``"metaworld_peg_insert_side"``."""
    return "metaworld_" + task.replace("-", "_")


def key_task(key: str) -> str:
    """Inverse of :func:`task_key`."""
    return key.removeprefix("metaworld_").replace("_", "-")


def final_score(values: list[float], last: int = FINAL_POINTS) -> float:
    """Mean of the last ``last`` evaluation points."""
    return float(np.mean(values[-last:])) if values else float("nan")


def per_task_scores(records: Iterable[dict], metric: str = "success_rates") -> dict[str, dict[str, float]]:
    """{method: {task: final score averaged over seeds}}."""
    scores: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for record in records:
        if record.get(metric):
            scores[record["method"]][record["task"]].append(final_score(record[metric]))
    return {method: {task: float(np.mean(v)) for task, v in tasks.items()} for method, tasks in scores.items()}


def budget_groups() -> dict[int, list[str]]:
    """{budget in env steps: [reference task keys]} from the paper's four difficulty groups."""
    from sb3_mwm.envs import METAWORLD_BUDGETS

    groups: dict[int, list[str]] = defaultdict(list)
    for task, budget in METAWORLD_BUDGETS.items():
        groups[budget].append(task_key(task))
    return dict(sorted(groups.items()))


def headline(scores: dict[str, dict[str, float]]) -> dict[str, dict[str, float]]:
    """{method: {"all": mean over tasks, "500K": ..., "1M": ..., ...}} over the tasks each method has."""
    out = {}
    for method, tasks in scores.items():
        row = {"all": float(np.mean(list(tasks.values())))}
        for budget, keys in budget_groups().items():
            present = [tasks[k] for k in keys if k in tasks]
            row[_budget_label(budget)] = float(np.mean(present)) if present else float("nan")
        out[method] = row
    return out


def _budget_label(budget: int) -> str:
    """Env steps as "500K", "1M", "1.01M" (budgets and evaluation points alike)."""
    return f"{budget / 1_000_000:g}M" if budget >= 1_000_000 else f"{budget // 1000}K"


def task_last_steps(results: list[dict]) -> dict[str, int]:
    """Each task's last evaluated step over its runs; a task whose runs have no evaluation point yet is absent."""
    last_steps: dict[str, int] = {}
    for record in results:
        if record.get("steps"):
            last_steps[record["task"]] = max(last_steps.get(record["task"], 0), max(record["steps"]))
    return last_steps


def clip_reference(reference: list[dict], last_steps: dict[str, int]) -> list[dict]:
    """The reference records of the tasks in ``last_steps``, each curve cut at that task's last step, so
    that a run shorter than the paper's budget (e.g. 50K env steps on a CPU) meets the paper at the same
    point rather than at its full-budget score."""
    clipped = []
    for record in reference:
        if record["task"] not in last_steps:
            continue
        keep = [i for i, step in enumerate(record["steps"]) if step <= last_steps[record["task"]]]
        clipped.append(
            {**record, **{key: [record[key][i] for i in keep] for key in ("steps", "success_rates") if key in record}}
        )
    return clipped
