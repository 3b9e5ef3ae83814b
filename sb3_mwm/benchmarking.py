"""Machinery of the benchmarks: resumable runs, local or Ray launchers, the paper's metric, summaries.

Used by ``benchmarks/metaworld50.py`` and ``benchmarks/dmc.py``. A run is one (task, seed): it trains,
evaluates every ``eval_every`` env steps, checkpoints the model and its replay, and writes its
evaluation points in the schema of the authors' reference file, so that a killed run resumes from its
last checkpoint and a finished one is skipped.
"""

from __future__ import annotations

import contextlib
import csv
import ctypes
import dataclasses
import importlib.metadata
import itertools
import json
import os
import pathlib
import platform
import shutil
import subprocess
import sys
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
    """Library versions, device (the CPU's model or GPU's name, its bf16 support), torch's CPU threads,
    precision, git commit and preset, stored with every result."""
    versions = {}
    for name in ("sb3-mwm", "torch", "stable-baselines3", "gymnasium", "metaworld", "mujoco", "dm-control"):
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    commit, dirty = git_state()
    import torch

    from sb3_mwm.common.precision import cpu_model, device_name, native_bf16

    device_type = device.split(":")[0]
    return {
        "versions": versions,
        "device": device,
        "device_name": device_name(device),
        "cpu_model": cpu_model(),
        "native_bf16": native_bf16(device_type),
        "torch_threads": torch.get_num_threads(),  # timings on a CPU depend on it (OMP_NUM_THREADS, --threads)
        "amp": amp,
        "git_commit": commit,
        "git_dirty": dirty,
        "preset": preset,
    }


def git_state() -> tuple[str | None, bool | None]:
    """(commit, whether tracked files have uncommitted changes) of the checkout this package runs from;
    ``(None, None)`` outside a git checkout (an installed wheel)."""
    here = pathlib.Path(__file__).parent

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", *args], capture_output=True, text=True, cwd=here, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return done.stdout if done.returncode == 0 else None

    commit = (git("rev-parse", "HEAD") or "").strip() or None
    if commit is None:
        return None, None
    status = git("status", "--porcelain", "--untracked-files=no")
    return commit, None if status is None else bool(status.strip())


def command_line(script: str, argv: list[str] | None) -> str:
    """The command that ran ``script`` (``argv`` as given to its ``main``, else ``sys.argv``), for its results."""
    import sys

    return " ".join(["python", script, *(sys.argv[1:] if argv is None else argv)])


# --- the evaluation protocol ---
EVAL_PROTOCOLS = {"authors": True, "mode": False}
"""Evaluation protocols by name -> whether the RSSM posterior is sampled (the actor takes its mode in both):
``"authors"`` is the authors' evaluation (``eval_state_mean: False``); ``"mode"`` is SB3's repeatable
``predict(deterministic=True)``."""
EVAL_SEED_BASE = 1_000_000
EVAL_SEED_STRIDE = 100_000
"""Evaluation episode seeds of run seed ``s`` lie in ``[BASE + s * STRIDE, BASE + (s + 1) * STRIDE)``."""


def eval_episode_seeds(run_seed: int, point: int, episodes: int) -> list[int]:
    """Reset seeds of the evaluation episodes at evaluation point ``point`` (0, 1, ...) of a run.

    They depend on the run's seed and the point only, never on the method: MWM and DreamerV2 at the same
    (seed, point) are evaluated on the same episodes (paired), two seeds never share one, and no episode
    repeats between the points of a run.
    """
    if run_seed < 0 or (point + 1) * episodes > EVAL_SEED_STRIDE:
        raise ValueError(f"no evaluation seeds for run seed {run_seed}, point {point}, {episodes} episodes")
    first = EVAL_SEED_BASE + run_seed * EVAL_SEED_STRIDE + point * episodes
    return list(range(first, first + episodes))


def resume_env_seed(run_seed: int, policy_steps: int) -> int:
    """Seed of the training env's first reset in a resumed segment (checkpoint at ``policy_steps``)."""
    return int(np.random.SeedSequence([run_seed, policy_steps, 0x5E5]).generate_state(1)[0] % 2**31)


def train_env_seed(run_seed: int, point: int) -> int:
    """Seed of the training env's reset after evaluation point ``point``: training goes on with a goal
    sequence of the run's own (an evaluation reseeds the env it runs on, which is the training env)."""
    return int(np.random.SeedSequence([run_seed, point, 0x7EA1]).generate_state(1)[0] % 2**31)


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
    checkpoint_minutes: float = 0.0
    """Also checkpoint between evaluation points once this many minutes have passed since the last
    checkpoint (0: at evaluation points only), so that a run stopped between two slow points loses at most
    that much. Training then goes in ``chunk_steps`` pieces, checkpointed at their ends."""
    keep_replay: bool = False
    """Keep the last checkpoint's replay when the run finishes (removed otherwise, as it is large), so that
    the run can be resumed to a larger budget with every transition it collected."""
    chunk_steps: int = 250
    """Policy steps per piece with ``checkpoint_minutes`` (250: one Meta-World episode, so that a checkpoint
    falls between episodes)."""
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
    eval_protocol: str = "authors"
    """A key of :data:`EVAL_PROTOCOLS`: ``"authors"`` samples the posterior, ``"mode"`` takes its mode."""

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


def algorithm_class(algo: str):
    """The class of a run's ``algo`` (``"mwm"`` or ``"dreamerv2"``); other names are an error."""
    from sb3_mwm import ALGORITHMS

    if algo not in ALGORITHMS:
        raise ValueError(f"Unknown algorithm {algo!r}; choose one of {sorted(ALGORITHMS)}")
    return ALGORITHMS[algo]


def check_overrides(algo: str, preset: str | None, env_id: str, overrides: dict) -> None:
    """Raise ``ValueError`` naming the problem if ``overrides`` (a run's ``--config``) hold a name that is neither a
    config field nor an argument of the algorithm, or a value the config rejects: a script checks its runs with this
    before any starts, so that a bad option stops it with its message instead of a traceback in every worker."""
    import inspect

    from sb3_mwm.common.algorithm import preset_for
    from sb3_mwm.common.config import MWMConfig, get_config

    algorithm = algorithm_class(algo)
    named = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    arguments = {  # the keyword arguments of our classes' constructors (SB3's own are not passed on)
        name
        for cls in algorithm.__mro__
        if cls.__module__.startswith("sb3_mwm") and "__init__" in vars(cls)
        for name, parameter in inspect.signature(cls.__init__).parameters.items()
        if parameter.kind in named
    } - {"self", "policy", "env", "preset", "seed", "device"}
    fields = {field.name for field in dataclasses.fields(MWMConfig)}
    config = {key: value for key, value in overrides.items() if key in fields or key not in arguments}
    preset = preset or preset_for(env_id)
    try:
        get_config(preset, **{**algorithm.preset_defaults(preset), **config})
    except TypeError as error:  # unknown names
        raise ValueError(f"{error}; or an argument of {algorithm.__name__}: {sorted(arguments - fields)}") from error


def metaworld_specs(tasks: list[str], seeds: list[int], budget_scale: float = 1.0, **common) -> list[RunSpec]:
    """Run specs for Meta-World ``tasks`` x ``seeds`` at the paper's budgets times ``budget_scale``.

    ``common`` holds the other :class:`RunSpec` fields; unknown task names and bad ``overrides`` (see
    :func:`check_overrides`) are an error.
    """
    from sb3_mwm.envs import METAWORLD_BUDGETS, METAWORLD_TASKS, metaworld_env_id

    unknown = sorted(set(tasks) - set(METAWORLD_BUDGETS))
    if unknown:
        raise ValueError(f"Unknown Meta-World task(s) {unknown}; known: {', '.join(METAWORLD_TASKS)}")
    if tasks:
        check_overrides(
            common.get("algo", RunSpec.algo),
            common.get("preset"),
            metaworld_env_id(tasks[0]),
            common.get("overrides", {}),
        )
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
    parser.add_argument(
        "--eval-protocol",
        choices=sorted(EVAL_PROTOCOLS),
        default="authors",
        help="authors: the RSSM posterior sampled, the actor's mode (the paper's); mode: both modes",
    )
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
    parser.add_argument("--checkpoint-every", type=int, default=5, help="evaluation points between checkpoints")
    parser.add_argument(
        "--checkpoint-minutes", type=float, default=0.0, help="also checkpoint between points this often (0: never)"
    )
    parser.add_argument(
        "--keep-replay", action="store_true", help="keep a finished run's replay, to resume it to a larger budget"
    )
    parser.add_argument("--threads", type=int, default=0, help="torch threads per worker (0: default)")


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
        "eval_protocol": args.eval_protocol,
        "fast_render": args.fast_render,
        "overrides": parse_overrides(args.config),
        "env_kwargs": parse_overrides(args.env_kwarg),
        "checkpoint_every": args.checkpoint_every,
        "checkpoint_minutes": args.checkpoint_minutes,
        "keep_replay": args.keep_replay,
        "threads": args.threads,
    }


def _write_json(path: pathlib.Path, data: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)  # atomic: a killed run never leaves half a file


def read_result(spec: RunSpec) -> dict | None:
    """The run's result file, if any."""
    path = spec.folder / "result.json"
    return json.loads(path.read_text()) if path.exists() else None


def training_log(run_folder: str | os.PathLike) -> tuple[list[str], list[dict[str, str]]]:
    """The training metrics of all of a run's segments (``logs/segment<k>/progress.csv``) as one table:
    its columns and rows in step order. Rows that a later segment made again (it resumed from a checkpoint
    taken before them, after its predecessor was killed) are the later segment's."""
    paths = sorted(pathlib.Path(run_folder).glob("logs/segment*/progress.csv"), key=lambda p: int(p.parent.name[7:]))
    columns: list[str] = []
    rows: list[dict[str, str]] = []
    for path in paths:
        with open(path, newline="") as file:
            reader = csv.DictReader(file)
            segment = list(reader)
            columns += [name for name in reader.fieldnames or [] if name not in columns]
        if segment:
            first = float(segment[0]["time/total_timesteps"])
            rows = [row for row in rows if float(row["time/total_timesteps"]) < first] + segment
    return columns, rows


def collect_runs(source: str | os.PathLike, out: str | os.PathLike) -> list[str]:
    """Copy each run's ``result.json`` under ``source/runs`` into ``out/runs/<run>/`` with its merged
    :func:`training_log` as ``training_log.csv`` (the small part of a run, to commit); returns the runs."""
    names = []
    for result in sorted(pathlib.Path(source).glob("runs/*/result.json")):
        target = pathlib.Path(out) / "runs" / result.parent.name
        target.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(result, target / "result.json")
        columns, rows = training_log(result.parent)
        if rows:
            with open(target / "training_log.csv", "w", newline="") as file:
                writer = csv.DictWriter(file, columns, restval="")
                writer.writeheader()
                writer.writerows(rows)
        names.append(result.parent.name)
    return names


def _evaluate(model, env, seeds: list[int], protocol: str) -> tuple[float, float]:
    from sb3_mwm.common.visuals import rollout

    results = rollout(
        model,
        env,
        episodes=len(seeds),
        deterministic=True,
        seed=seeds[0],
        episode_seeds=seeds,
        sample_posterior=EVAL_PROTOCOLS[protocol],
    )
    return float(np.mean([r["success"] for r in results])), float(np.mean([r["return"] for r in results]))


def _segment_record(model) -> dict:
    """Where and on what code one (resumed) segment of a run ran: a part of :func:`environment_record`."""
    record = environment_record(str(model.device), None, model.policy.amp)
    return {
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "policy_steps": int(model.num_timesteps),
        **{key: record[key] for key in ("git_commit", "git_dirty", "device_name", "cpu_model", "torch_threads", "amp")},
        "torch": record["versions"]["torch"],
    }


class RunLocked(RuntimeError):
    """Another process is running this run (its folder's ``run.lock`` is held)."""


@contextlib.contextmanager
def run_lock(folder: pathlib.Path):
    """Hold ``folder/run.lock`` for one process at a time, or raise :class:`RunLocked` at once.

    Two processes on one run folder (two queues, or a queue and a resume by hand) would both write its
    checkpoint, replay and record. The lock is the kernel's (``flock``): it goes with the process that held
    it, however that process ends, so a killed run never leaves its folder locked. Without ``fcntl`` (not
    POSIX) nothing is locked.
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        yield
        return
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "run.lock", "a+") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            raise RunLocked(f"{folder} is being run by {holder}: one process per run folder") from None
        handle.truncate(0)
        handle.write(f"pid {os.getpid()} on {platform.node()} since {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
        handle.flush()
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def run_one(spec: RunSpec, max_points: int | None = None) -> dict:
    """Train and evaluate one run, resuming from its checkpoint; returns its result record.

    A run that finished with ``keep_replay`` goes on to a larger ``budget`` (its replay grown to hold it).
    One process at a time runs a folder: another raises :class:`RunLocked` before touching it.

    ``max_points`` stops after that many new evaluation points (for tests of resumption).
    """
    if spec.eval_protocol not in EVAL_PROTOCOLS:
        raise ValueError(f"eval_protocol must be one of {sorted(EVAL_PROTOCOLS)}, got {spec.eval_protocol!r}")
    with run_lock(spec.folder):
        return _run_one(spec, max_points)


def _run_one(spec: RunSpec, max_points: int | None) -> dict:
    import gymnasium as gym
    import torch

    import sb3_mwm  # noqa: F401  (registers the envs)

    if spec.threads:
        torch.set_num_threads(spec.threads)
    folder = spec.folder
    result = read_result(spec)
    recorded = set(result.get("steps", [])) if result is not None else set()
    done = result is not None and all(point * spec.action_repeat in recorded for point in spec.eval_points())
    if done and result.get("finished"):
        return result
    algorithm = algorithm_class(spec.algo)
    kwargs = {"fast_render": spec.fast_render} if spec.env_id.startswith(("MetaWorld", "DMC")) else {}
    checkpoint, replay = folder / "checkpoint.zip", folder / "replay"
    recovered = _recover_checkpoint(folder)
    if recovered:
        print(f"{spec.name}: checkpoint {recovered}", flush=True)
    if result is not None and checkpoint.exists() != (replay / "meta.json").exists():
        # Starting over would overwrite hours of a run's record: let a person decide.
        finished = " (it finished without keep_replay, which removes the replay)" if result.get("finished") else ""
        raise RuntimeError(
            f"{folder} has {'a checkpoint but no replay' if checkpoint.exists() else 'a replay but no checkpoint'}"
            f"{finished}; resuming needs both. Move the folder away to start the run over."
        )
    extended = result is not None and result.get("finished") and not done
    if extended and not checkpoint.exists():
        # Only the record is left (e.g. copied from the repository onto a new machine): starting over would
        # replace a finished run's record with a new run's.
        raise RuntimeError(
            f"{folder} holds a finished run's record but neither its checkpoint nor its replay; resuming it to a "
            "larger budget needs both. Move the folder away to run it again from the start."
        )
    # A run in progress resumed with another budget (e.g. a queue restarted to run straight to 100K).
    resized = result is not None and not result.get("finished") and result.get("budget") != spec.budget
    if extended or resized:  # resumed to a larger budget: training goes on with all of the run's data
        result["finished"] = False
        budgets = result.setdefault("budgets", [result["budget"]])
        if budgets[-1] != spec.budget:  # not again where an extension was killed before its first record
            budgets.append(spec.budget)
        result["budget"] = spec.budget
    replay_size = spec.eval_points()[-1] + 1000  # every step of the budget (not the default 2M steps)
    env = gym.make(spec.env_id, **kwargs, **spec.env_kwargs)
    env_seed = None  # the training env's seed of a resumed segment
    if checkpoint.exists() and (replay / "meta.json").exists() and result is not None:
        model = algorithm.load(checkpoint, env=env, device=spec.device)
        if model.buffer_size < replay_size:  # resumed to a larger budget: no transition of the run is overwritten
            model.buffer_size = replay_size
            model.config = model.config.replace(buffer_size=replay_size)
        model.load_replay_buffer(replay)
        # A fresh env: a goal sequence of this run's own, new for the step the checkpoint was taken at.
        env_seed = resume_env_seed(spec.seed, model.num_timesteps)
        model.env.seed(env_seed)
    else:
        # A replay sized to the run's budget, not the default 2M steps (a 50K-env-step run needs 25K).
        overrides = {"buffer_size": replay_size, **spec.overrides}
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
            "config": json.loads(json.dumps(dataclasses.asdict(model.config))),  # every field, resolved
            "evaluation": {
                "protocol": spec.eval_protocol,
                "posterior": "sampled" if EVAL_PROTOCOLS[spec.eval_protocol] else "mode",
                "actor": "mode",
                "episodes": spec.eval_episodes,
                "env": "the training env, reset with each episode's seed; training then goes on from train_env_seeds",
                "episode_seeds": [],
            },
            "train_env_seeds": [],
            "segments": [],
        }
    result.setdefault("segments", []).append(_segment_record(model))
    if extended or resized:
        result["segments"][-1].update(budget=spec.budget, buffer_size=int(model.buffer_size))
    if env_seed is not None:
        result["segments"][-1]["env_seed"] = env_seed
    # Training metrics as CSV, one file per resumed segment (SB3's CSV writer truncates an existing file).
    from stable_baselines3.common.logger import configure

    segment = len(list((folder / "logs").glob("segment*")))
    model.set_logger(configure(str(folder / "logs" / f"segment{segment}"), ["csv"]))
    # Evaluate on the training env itself (one env per process: several Meta-World renderers in one
    # process corrupt frames upstream); the next learn() resets it and starts a new replay episode.
    eval_env = model.env.envs[0].unwrapped
    start, new_points = time.time(), 0

    def write_progress() -> None:
        """result.json and progress.json as they stand, beside every checkpoint: a segment that is killed
        after a checkpoint between two points is still in the record of the run that resumes from it."""
        nonlocal start
        result["seconds"] = result.get("seconds", 0.0) + time.time() - start
        start = time.time()
        _write_json(folder / "result.json", result)
        _write_json(
            folder / "progress.json",
            {"policy_steps": model.num_timesteps, "total": spec.eval_points()[-1], "seconds": result["seconds"]},
        )

    try:
        for point in spec.eval_points():
            if point * spec.action_repeat in result["steps"]:
                continue
            if model.num_timesteps < point:
                _learn_until(model, point, spec, after_checkpoint=write_progress)
            index = len(result["steps"])
            seeds = eval_episode_seeds(spec.seed, index, spec.eval_episodes)
            success, episode_return = _evaluate(model, eval_env, seeds, spec.eval_protocol)
            # The env was used for evaluation: training goes on from a reset with a seed of this run's own.
            next_seed = train_env_seed(spec.seed, index)
            model.env.seed(next_seed)
            model._last_obs = None
            result["evaluation"]["episode_seeds"].append(seeds)
            result["train_env_seeds"].append(next_seed)
            result["steps"].append(int(model.num_timesteps * spec.action_repeat))
            result["success_rates"].append(success)
            result["returns"].append(episode_return)
            new_points += 1
            last = point == spec.eval_points()[-1]
            if last or len(result["steps"]) % spec.checkpoint_every == 0 or (max_points and new_points >= max_points):
                _checkpoint(model, folder)
            result["finished"] = last
            write_progress()
            if max_points and new_points >= max_points and not last:
                break
        if result["finished"] and not spec.keep_replay:
            shutil.rmtree(replay, ignore_errors=True)  # the final model stays; the replay is large
    finally:
        model.logger.close()  # the segment's progress.csv, flushed and closed, on an error too
        env.close()
    return result


def _learn_until(model, point: int, spec: RunSpec, after_checkpoint=None) -> None:
    """Train to ``point`` policy steps, checkpointing every ``spec.checkpoint_minutes`` (if set) between pieces
    and calling ``after_checkpoint()`` after each of those checkpoints."""
    chunk = spec.chunk_steps if spec.checkpoint_minutes else point  # without timed checkpoints: one piece
    last = time.time()
    while model.num_timesteps < point:
        model.learn(min(chunk, point - model.num_timesteps), reset_num_timesteps=model.num_timesteps == 0)
        if (
            spec.checkpoint_minutes
            and model.num_timesteps < point
            and time.time() - last >= 60 * spec.checkpoint_minutes
        ):
            _checkpoint(model, spec.folder)
            if after_checkpoint is not None:
                after_checkpoint()
            last = time.time()


def _checkpoint(model, folder: pathlib.Path) -> None:
    """Save model and replay as one pair: both written beside the current pair first, then swapped in by
    renames that :func:`_recover_checkpoint` finishes or undoes after a kill at any moment (a machine's shutdown
    kills the runs wherever they are), so a resume never meets a replay newer than its model, nor none."""
    replay, fresh, old = folder / "replay", folder / "replay.new", folder / "replay.old"
    model_new = folder / "checkpoint.tmp.zip"
    _recover_checkpoint(folder)  # the leftovers of a checkpoint killed part-way, if any
    model.save_replay_buffer(fresh)
    model.save(model_new)
    if replay.exists():
        os.replace(replay, old)
    os.replace(fresh, replay)
    os.replace(model_new, folder / "checkpoint.zip")
    shutil.rmtree(old, ignore_errors=True)


def _recover_checkpoint(folder: pathlib.Path) -> str | None:
    """Bring a checkpoint killed part-way back to a consistent (model, replay) pair; returns what it did.

    Killed between the two replay renames: the old pair is restored. Killed while the new pair was being
    written: it is dropped, the old pair stands. Killed after the new replay was swapped in: the new model,
    complete by then, goes in beside it (a partial one, left by the runner before this order, is dropped).
    """
    import zipfile

    replay, fresh, old = folder / "replay", folder / "replay.new", folder / "replay.old"
    model_new, done = folder / "checkpoint.tmp.zip", None
    if not replay.exists() and old.exists():
        os.replace(old, replay)
        done = "restored the previous replay (killed between the replay's renames); the new pair dropped"
    elif fresh.exists():
        done = "dropped a new pair killed while being written; the previous pair stands"
    elif model_new.exists():
        try:
            with zipfile.ZipFile(model_new):
                pass
        except zipfile.BadZipFile:
            done = "dropped a partial model written after its replay (the runner's earlier order)"
        else:
            os.replace(model_new, folder / "checkpoint.zip")
            done = "installed the new model beside its replay (killed between the renames)"
    shutil.rmtree(fresh, ignore_errors=True)
    model_new.unlink(missing_ok=True)
    shutil.rmtree(old, ignore_errors=True)
    return done


# --- launchers ---
def _die_with_parent() -> None:
    """Linux: have the kernel SIGTERM this worker when the launcher that started it dies.

    A launcher killed by a signal (a queue stopped by hand, a machine's shutdown) runs no clean-up, and its pool
    workers would train on, orphaned, beside the next queue that resumes the same run.
    """
    import multiprocessing
    import signal

    parent = multiprocessing.parent_process()
    if parent is None or not sys.platform.startswith("linux"):  # Ray's workers, other systems
        return
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent.pid:  # it died before that line: nothing would signal this worker now
        os.kill(os.getpid(), signal.SIGTERM)


def _run_in_worker(spec: RunSpec) -> dict:
    os.environ.setdefault("MUJOCO_GL", "egl")
    _die_with_parent()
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
    steps were made by another process and say nothing about this one's speed)."""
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
    """Run every spec (skipping finished ones) with N local worker processes or as Ray tasks.

    A run another process holds (:class:`RunLocked`) is skipped and the others go on; then the skipped
    ones are raised as one :class:`RunLocked`.
    """
    pending = [s for s in specs if not (read_result(s) or {}).get("finished")]
    locked = []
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
                    try:
                        futures.pop(name).get()  # re-raise a worker's error here
                    except RunLocked as error:
                        locked.append(str(error))
                        continue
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
                name = futures.pop(ref)
                try:
                    ray.get(ref)
                except RunLocked as error:  # Ray's task error is also an instance of the task's own
                    locked.append(str(error))
                    continue
                done.add(name)
            print_fn(_status(specs, done, set(futures.values()), started, start_steps))
    else:
        raise ValueError(f"launcher must be 'local' or 'ray', got {launcher!r}")
    if locked:
        raise RunLocked(f"{len(locked)} run(s) skipped, the others ran: " + "; ".join(locked))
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
    return markdown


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
    ahead only where the CI of P(improvement) excludes 0.5 (Agarwal et al. 2021); otherwise the two are
    not separated. With one run per task no method is called ahead: a stratified bootstrap of one run
    per task resamples nothing, so its "CI" is the point itself. Empty where either method has no
    aggregate."""
    names = [_METHOD_NAMES.get(m, m) for m in (first, second)]

    def clause(agg: dict) -> str:
        i, p = len(agg["steps"]) - 1, agg["improvement"][f"{first} > {second}"]
        a, b = (_ci_cell(agg["methods"][m]["iqm"][i], agg["methods"][m]["iqm_ci"][i]) for m in (first, second))
        low, high = p["ci"][i]
        if agg["runs_per_task"] < 2:
            verdict, because = "not called", "one run per task: its bootstrap CI has no spread"
        else:
            verdict = f"{names[0]} ahead" if low > 0.5 else f"{names[1]} ahead" if high < 0.5 else "not separated"
            because = "its CI excludes 0.5" if verdict != "not separated" else "its CI includes 0.5"
        probability = _ci_cell(p["value"][i], p["ci"][i])
        return (
            f"{names[0]} IQM {a} vs {names[1]} {b}, P({names[0]} > {names[1]}) = {probability}: {verdict} ({because})"
        )

    def has_both(agg: dict | None) -> bool:
        return bool(agg and agg.get("steps")) and {first, second} <= set(agg["methods"])

    if not has_both(ours):
        return ""
    step = ours["steps"][-1]
    statement = (
        f"At {_budget_label(step)} env steps over {len(ours['tasks'])} task(s) × {ours['runs_per_task']} "
        f"seed(s): {clause(ours)}."
    )
    if has_both(paper) and paper["steps"][-1] == step:
        statement += f" The paper on the same tasks ({paper['runs_per_task']} seeds): {clause(paper)}."
    return statement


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
