"""Machinery of the benchmarks: resumable runs, local or Ray launchers, the paper's metric, summaries.

Used by ``benchmarks/metaworld50.py`` and ``benchmarks/dmc.py``. A run is one (task, seed): it trains,
evaluates every ``eval_every`` env steps, checkpoints the model and its replay, and writes its
evaluation points in the schema of the authors' reference file, so that a killed run resumes from its
last checkpoint and a finished one is skipped.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import itertools
import json
import os
import pathlib
import shutil
import subprocess
import time
from collections import defaultdict
from collections.abc import Iterable

import numpy as np

REFERENCE_FILE = pathlib.Path(__file__).parent / "data" / "mwm_metaworld_scores.json"
FINAL_POINTS = 5  # the paper's metric: mean of each run's last five evaluation points (last 100K env steps)


# --- the paper's metric on the reference curves ---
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


# --- provenance ---
def environment_record(device: str, preset: str | None, amp: str | None = None) -> dict:
    """Library versions, device (the CPU's model or GPU's name, its bf16 support), precision, git commit
    and preset, stored with every result."""
    versions = {}
    for name in ("sb3-mwm", "torch", "stable-baselines3", "gymnasium", "metaworld", "mujoco", "dm-control"):
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=pathlib.Path(__file__).parent, timeout=10
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    from sb3_mwm.common.precision import cpu_model, device_name, native_bf16

    device_type = device.split(":")[0]
    return {
        "versions": versions,
        "device": device,
        "device_name": device_name(device),
        "cpu_model": cpu_model(),
        "native_bf16": native_bf16(device_type),
        "amp": amp,
        "git_commit": commit or None,
        "preset": preset,
    }


def command_line(script: str, argv: list[str] | None) -> str:
    """The command that ran ``script`` (``argv`` as given to its ``main``, else ``sys.argv``), for its results."""
    import sys

    return " ".join(["python", script, *(sys.argv[1:] if argv is None else argv)])


# --- one resumable run ---
@dataclasses.dataclass
class RunSpec:
    """One (task, seed) run of a benchmark."""

    env_id: str
    task: str
    """The name used in records (``metaworld_<task>`` for Meta-World, the env id otherwise)."""
    seed: int
    algo: str = "mwm"
    budget: int = 500_000
    """Env steps."""
    preset: str | None = None
    device: str = "auto"
    out: str = "benchmarks/out"
    eval_every: int = 20_000
    """Env steps between evaluations."""
    first_eval: int = 10_000
    """Env steps of the first evaluation (the authors evaluate right after the 10K-step prefill)."""
    eval_episodes: int = 10
    checkpoint_every: int = 5
    """Evaluation points between checkpoints of the model and its replay."""
    action_repeat: int = 2
    fast_render: bool = False
    threads: int = 0
    """torch threads in the worker (0: torch's default)."""
    overrides: dict = dataclasses.field(default_factory=dict)
    """MWMConfig fields."""
    env_kwargs: dict = dataclasses.field(default_factory=dict)
    """Extra ``gym.make`` arguments (e.g. a short ``episode_length`` for quick checks; not the paper's protocol)."""
    label: str | None = None
    """Method name in records and plots (default: ``algo``), e.g. an ablation variant."""
    command: str | None = None
    """The command line that started the run, kept in its result (a resumed run keeps the first)."""

    @property
    def method(self) -> str:
        """The record's ``method``."""
        return self.label or self.algo

    @property
    def name(self) -> str:
        """Folder name of the run."""
        return f"{self.method}_{self.task}_seed{self.seed}"

    @property
    def folder(self) -> pathlib.Path:
        """Where the run keeps its files."""
        return pathlib.Path(self.out) / "runs" / self.name

    def eval_points(self) -> list[int]:
        """Policy steps after which the agent is evaluated."""
        env_steps = range(self.first_eval, self.budget + 1, self.eval_every)
        return [step // self.action_repeat for step in env_steps]


def metaworld_specs(tasks: list[str], seeds: list[int], budget_scale: float = 1.0, **common) -> list[RunSpec]:
    """Run specs for Meta-World ``tasks`` x ``seeds`` at the paper's budgets times ``budget_scale``.

    ``common`` holds the other :class:`RunSpec` fields; unknown task names are an error.
    """
    from sb3_mwm.envs import METAWORLD_BUDGETS, METAWORLD_TASKS, metaworld_env_id

    unknown = sorted(set(tasks) - set(METAWORLD_BUDGETS))
    if unknown:
        raise ValueError(f"Unknown Meta-World task(s) {unknown}; known: {', '.join(METAWORLD_TASKS)}")
    first_eval = common.get("first_eval", RunSpec.first_eval)
    return [
        RunSpec(
            env_id=metaworld_env_id(task),
            task=task_key(task),
            seed=seed,
            budget=max(int(METAWORLD_BUDGETS[task] * budget_scale), first_eval),
            **common,
        )
        for task in tasks
        for seed in seeds
    ]


def add_run_arguments(parser, *, preset: str, out: str, eval_episodes: int = 10) -> None:
    """The command-line arguments every benchmark script shares: where its runs execute, how they are
    evaluated, and config overrides (``--config KEY=VALUE``)."""
    parser.add_argument("--preset", default=preset)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--out", default=out)
    parser.add_argument("--launcher", choices=["local", "ray"], default="local")
    parser.add_argument("--workers", type=int, default=1, help="local worker processes (one env each)")
    parser.add_argument("--ray-address", default=None)
    parser.add_argument("--eval-every", type=int, default=20_000, help="env steps between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=eval_episodes)
    parser.add_argument("--config", "-c", action="append", default=[], metavar="KEY=VALUE", help="any MWMConfig field")
    parser.add_argument("--poll", type=float, default=30.0, help="seconds between progress lines")


def add_metaworld_arguments(parser) -> None:
    """The Meta-World protocol's further arguments (used with :func:`metaworld_run_fields`)."""
    parser.add_argument("--budget-scale", type=float, default=1.0, help="fraction of the paper's budgets")
    parser.add_argument("--first-eval", type=int, default=10_000, help="env steps of the first evaluation")
    parser.add_argument("--fast-render", action="store_true", help="no shadows / multisampling (not the paper's look)")
    parser.add_argument(
        "--env-kwarg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="extra env argument, e.g. episode_length=50 for quick checks (not the paper's protocol)",
    )


def metaworld_run_fields(args) -> dict:
    """The :class:`RunSpec` fields that :func:`add_run_arguments` + :func:`add_metaworld_arguments` set."""
    from sb3_mwm.common.config import parse_overrides

    return {
        "preset": args.preset,
        "device": args.device,
        "out": args.out,
        "eval_every": args.eval_every,
        "first_eval": args.first_eval,
        "eval_episodes": args.eval_episodes,
        "fast_render": args.fast_render,
        "overrides": parse_overrides(args.config),
        "env_kwargs": parse_overrides(args.env_kwarg),
    }


def _write_json(path: pathlib.Path, data: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)  # atomic: a killed run never leaves half a file


def read_result(spec: RunSpec) -> dict | None:
    """The run's result file, if any."""
    path = spec.folder / "result.json"
    return json.loads(path.read_text()) if path.exists() else None


def _evaluate(model, env, episodes: int, seed: int) -> tuple[float, float]:
    from sb3_mwm.common.visuals import rollout

    results = rollout(model, env, episodes=episodes, deterministic=True, seed=seed)
    return float(np.mean([r["success"] for r in results])), float(np.mean([r["return"] for r in results]))


def run_one(spec: RunSpec, max_points: int | None = None) -> dict:
    """Train and evaluate one run, resuming from its checkpoint; returns its result record.

    ``max_points`` stops after that many new evaluation points (for tests of resumption).
    """
    import gymnasium as gym
    import torch

    from sb3_mwm import MWM, DreamerV2  # registers the envs too

    if spec.threads:
        torch.set_num_threads(spec.threads)
    folder = spec.folder
    folder.mkdir(parents=True, exist_ok=True)
    result = read_result(spec)
    if result is not None and result.get("finished"):
        return result
    algorithm = {"mwm": MWM, "dreamerv2": DreamerV2}[spec.algo]
    kwargs = {"fast_render": spec.fast_render} if spec.env_id.startswith(("MetaWorld", "DMC")) else {}
    env = gym.make(spec.env_id, **kwargs, **spec.env_kwargs)
    checkpoint, replay = folder / "checkpoint.zip", folder / "replay"
    if checkpoint.exists() and (replay / "meta.json").exists() and result is not None:
        model = algorithm.load(checkpoint, env=env, device=spec.device)
        model.load_replay_buffer(replay)
    else:
        # A replay sized to the run's budget, not the default 2M steps (a 50K-env-step run needs 25K).
        overrides = {"buffer_size": spec.eval_points()[-1] + 1000, **spec.overrides}
        model = algorithm(env, preset=spec.preset, seed=spec.seed, device=spec.device, **overrides)
        result = {
            "task": spec.task,
            "seed": spec.seed,
            "method": spec.method,
            "steps": [],
            "success_rates": [],
            "returns": [],
            "finished": False,
            "budget": spec.budget,
            "command": spec.command,
            **environment_record(str(model.device), model.config.preset, model.policy.amp),
        }
    # Training metrics as CSV, one file per resumed segment (SB3's CSV writer truncates an existing file).
    from stable_baselines3.common.logger import configure

    segment = len(list((folder / "logs").glob("segment*")))
    model.set_logger(configure(str(folder / "logs" / f"segment{segment}"), ["csv"]))
    # Evaluate on the training env itself (one env per process: several Meta-World renderers in one
    # process corrupt frames upstream); the next learn() resets it and starts a new replay episode.
    eval_env = model.env.envs[0].unwrapped
    start, new_points = time.time(), 0
    for point in spec.eval_points():
        if point * spec.action_repeat in result["steps"]:
            continue
        if model.num_timesteps < point:
            model.learn(point - model.num_timesteps, reset_num_timesteps=model.num_timesteps == 0)
        success, episode_return = _evaluate(model, eval_env, spec.eval_episodes, seed=10_000 + len(result["steps"]))
        model._last_obs = None  # the env was used for evaluation: reset it before training goes on
        result["steps"].append(int(model.num_timesteps * spec.action_repeat))
        result["success_rates"].append(success)
        result["returns"].append(episode_return)
        new_points += 1
        last = point == spec.eval_points()[-1]
        if last or len(result["steps"]) % spec.checkpoint_every == 0 or (max_points and new_points >= max_points):
            _checkpoint(model, folder)
        result["finished"] = last
        result["seconds"] = result.get("seconds", 0.0) + time.time() - start
        start = time.time()
        _write_json(folder / "result.json", result)
        _write_json(
            folder / "progress.json",
            {"policy_steps": model.num_timesteps, "total": spec.eval_points()[-1], "seconds": result["seconds"]},
        )
        if max_points and new_points >= max_points and not last:
            break
    if result["finished"]:
        shutil.rmtree(replay, ignore_errors=True)  # the final model stays; the replay is large
    env.close()
    return result


def _checkpoint(model, folder: pathlib.Path) -> None:
    """Save replay then model, each swapped in atomically."""
    replay, fresh, old = folder / "replay", folder / "replay.new", folder / "replay.old"
    shutil.rmtree(fresh, ignore_errors=True)
    model.save_replay_buffer(fresh)
    if replay.exists():
        os.replace(replay, old)
    os.replace(fresh, replay)
    shutil.rmtree(old, ignore_errors=True)
    model.save(folder / "checkpoint.tmp.zip")
    os.replace(folder / "checkpoint.tmp.zip", folder / "checkpoint.zip")


# --- launchers ---
def _run_in_worker(spec: RunSpec) -> dict:
    os.environ.setdefault("MUJOCO_GL", "egl")
    return run_one(spec)


def _policy_steps(specs: list[RunSpec], done: set[str]) -> dict[str, int]:
    """Policy steps each run has reached (its budget once finished), from its progress file."""
    steps = {}
    for spec in specs:
        progress_file = spec.folder / "progress.json"
        current = json.loads(progress_file.read_text())["policy_steps"] if progress_file.exists() else 0
        steps[spec.name] = spec.eval_points()[-1] if spec.name in done else current
    return steps


def _status(specs: list[RunSpec], done: set[str], running: set[str], started: float, start_steps: int = 0) -> str:
    """One status block; the ETA counts only the steps made since `started` (a resumed run's earlier
    steps were made in another session and say nothing about this one's speed)."""
    steps = _policy_steps(specs, done)
    total_steps = sum(spec.eval_points()[-1] for spec in specs)
    done_steps = sum(steps.values())
    lines = [f"  {s.name}: {steps[s.name]:,}/{s.eval_points()[-1]:,} policy steps" for s in specs if s.name in running]
    elapsed = time.time() - started
    made = done_steps - start_steps
    rate = made / elapsed if elapsed > 0 and made > 0 else 0.0
    queued = len(specs) - len(done) - len(running)
    head = f"runs done {len(done)} / running {len(running)} / queued {queued}"
    head += f" | {done_steps:,}/{total_steps:,} policy steps"
    if rate:
        eta = (total_steps - done_steps) / rate
        head += f" | ETA {eta / 3600:.1f} h" if eta >= 3600 else f" | ETA {eta / 60:.0f} min"
    return "\n".join([head, *lines])


def run_all(
    specs: list[RunSpec],
    launcher: str = "local",
    workers: int = 1,
    ray_address: str | None = None,
    poll_seconds: float = 30.0,
    print_fn=print,
) -> list[dict]:
    """Run every spec (skipping finished ones) with N local worker processes or as Ray tasks."""
    pending = [s for s in specs if not (read_result(s) or {}).get("finished")]
    done = {s.name for s in specs} - {s.name for s in pending}
    started, start_steps = time.time(), sum(_policy_steps(specs, done).values())
    if launcher == "local":
        import multiprocessing as mp

        # One run per process (maxtasksperchild=1): one env per process, fresh GL state every run.
        with mp.get_context("spawn").Pool(max(workers, 1), maxtasksperchild=1) as pool:
            futures = {spec.name: pool.apply_async(_run_in_worker, (spec,)) for spec in pending}
            while futures:
                finished = [name for name, future in futures.items() if future.ready()]
                for name in finished:
                    futures.pop(name).get()  # re-raise a worker's error here
                    done.add(name)
                running = set(list(futures)[:workers])
                print_fn(_status(specs, done, running, started, start_steps))
                if futures:
                    time.sleep(poll_seconds)
    elif launcher == "ray":
        try:
            import ray
        except ImportError as error:
            raise ImportError("--launcher ray needs `pip install 'sb3-mwm[bench]'` (ray)") from error
        ray.init(address=ray_address)
        remote = ray.remote(num_gpus=1 if _wants_gpu(specs) else 0)(_run_in_worker)
        futures = {remote.remote(spec): spec.name for spec in pending}
        while futures:
            ready, _ = ray.wait(list(futures), timeout=poll_seconds)
            for ref in ready:
                ray.get(ref)
                done.add(futures.pop(ref))
            print_fn(_status(specs, done, set(futures.values()), started, start_steps))
    else:
        raise ValueError(f"launcher must be 'local' or 'ray', got {launcher!r}")
    return [read_result(spec) for spec in specs]


def _wants_gpu(specs: list[RunSpec]) -> bool:
    return any(spec.device.startswith("cuda") for spec in specs)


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
        f"commit {_distinct(results, 'git_commit', 7)}, versions {json.dumps(record.get('versions', {}))}.",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    lines += [
        "| " + " | ".join([str(r[0])] + ["—" if np.isnan(v) else f"{v:.3f}" for v in r[1:]]) + " |" for r in table_rows
    ]
    lines += ["", *points_table(results, reference if metric == "success_rates" else [], metric)]
    markdown = "\n".join(lines) + "\n"
    (out / "summary.md").write_text(markdown)
    plot_curves(results, reference if metric == "success_rates" else [], out / "curves.png", metric)
    return markdown


def _distinct(results: list[dict], key: str, chars: int | None = None) -> str:
    """The distinct values of ``key`` (each cut to ``chars``), in order of first appearance, joined by " / "."""
    return " / ".join(dict.fromkeys(str(r.get(key))[:chars] for r in results)) or "None"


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


def points_table(results: list[dict], reference: list[dict], metric: str = "success_rates") -> list[str]:
    """Markdown lines: each (task, method)'s mean over seeds at each evaluation point (the seeds' values in
    brackets), the paper's MWM and DreamerV2 at our last point, and each run's wall time and precision.

    Runs far shorter than the paper's budgets (e.g. 50K env steps on a CPU) are read here, point by
    point, rather than with the paper's last-five-points metric.
    """
    by_key: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for record in results:
        if record.get(metric):
            by_key[record["task"], record["method"]].append(record)
    steps = sorted({step for runs in by_key.values() for r in runs for step in r["steps"]})
    shown = steps if len(steps) <= 10 else steps[-5:]
    header = ["task", "method", "seeds", *(_budget_label(step) for step in shown)]
    header += ["paper MWM", "paper DreamerV2", "minutes per run", "precision"]
    lines = [
        f"{'Success rate' if metric == 'success_rates' else 'Return'} at each evaluation point: mean over seeds "
        "(each seed's value); the paper's columns are its mean over seeds at our last point.",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    for (task, method), runs in sorted(by_key.items()):
        runs = sorted(runs, key=lambda r: r["seed"])
        cells = [key_task(task) if task.startswith("metaworld_") else task, method, str(len(runs))]
        for step in shown:
            values = [r[metric][r["steps"].index(step)] for r in runs if step in r["steps"]]
            cells.append(f"{np.mean(values):.2f} ({' / '.join(f'{v:.2f}' for v in values)})" if values else "—")
        last = max(step for r in runs for step in r["steps"])
        for paper_method in ("mwm", "dreamerv2"):
            values = [
                r[metric][r["steps"].index(last)]
                for r in reference
                if r["task"] == task and r["method"] == paper_method and last in r["steps"]
            ]
            cells.append(f"{np.mean(values):.2f}" if values else "—")
        cells.append(" / ".join(f"{r.get('seconds', float('nan')) / 60:.0f}" for r in runs))
        cells.append(" / ".join(sorted({str(r.get("amp")) for r in runs})))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def plot_curves(results: list[dict], reference: list[dict], path, metric: str = "success_rates") -> list[str]:
    """One panel per task: our mean curve with the seeds' spread over the paper's MWM and DreamerV2.

    Returns the legend's labels: every curve drawn in any panel, each with one colour in all panels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({r["task"] for r in results})
    columns = min(5, len(tasks))
    rows = int(np.ceil(len(tasks) / columns))
    figure, axes = plt.subplots(rows, columns, figsize=(3.2 * columns, 2.6 * rows), squeeze=False)
    styles = {"paper mwm": ("tab:blue", "--"), "paper dreamerv2": ("tab:orange", "--")}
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
    for ax, task in zip(axes.flat, tasks):
        curves = defaultdict(list)
        for r in results:
            if r["task"] == task and r.get(metric):
                curves[f"ours {r['method']}"].append((r["steps"], r[metric]))
        for r in clipped:
            if r["task"] == task and r["steps"]:
                curves[f"paper {r['method']}"].append((r["steps"], r[metric]))
        for label, runs in sorted(curves.items()):
            length = min(len(s) for s, _ in runs)
            steps = np.asarray(runs[0][0][:length]) / scale
            values = np.array([v[:length] for _, v in runs])
            color, style = styles[label]
            ax.plot(steps, values.mean(0), style, color=color, label=label, linewidth=1.5)
            if len(runs) > 1:
                ax.fill_between(steps, values.min(0), values.max(0), color=color, alpha=0.15)
        ax.set_title(key_task(task) if task.startswith("metaworld_") else task, fontsize=9)
        ax.set_xlabel(f"env steps ({unit})", fontsize=8)
        if metric == "success_rates":
            ax.set_ylim(-0.05, 1.05)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(tasks) :]:
        ax.axis("off")
    legend = {}  # every panel's curves: a method run on some tasks only is in the legend too
    for ax in axes.flat:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            legend.setdefault(label, handle)
    labels = sorted(legend)
    figure.tight_layout()
    handles = [legend[label] for label in labels]
    figure.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=4, fontsize=8)
    figure.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(figure)
    return labels
