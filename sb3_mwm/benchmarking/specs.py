"""Run specs and the benchmark scripts' shared arguments."""

from __future__ import annotations

import dataclasses
import pathlib

from sb3_mwm.benchmarking.protocol import EVAL_PROTOCOLS
from sb3_mwm.benchmarking.reference import task_key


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


def algorithm_policy(algo: str, observation_space, action_space, preset: str, overrides: dict | None = None):
    """A fresh policy of ``algo`` with the config it trains with on ``preset`` (its own settings over the
    preset's, ``overrides`` over both), without an algorithm or an env: for probes and parameter counts."""
    from sb3_mwm.common.config import get_config

    cls = algorithm_class(algo)
    config = get_config(preset, **{**cls.preset_defaults(preset), **(overrides or {})})
    return cls.policy_aliases[cls.default_policy](observation_space, action_space, config=config)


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


def dmc_specs(tasks: list[str], seeds: list[int], budget: int, **common) -> list[RunSpec]:
    """Run specs for DeepMind Control ``tasks`` (``"WalkerWalk"``, ...) x ``seeds``, ``budget`` env steps each,
    evaluated every ``eval_every`` from the first ``eval_every`` on.

    ``common`` holds the other :class:`RunSpec` fields; unknown task names and bad ``overrides`` are an error.
    """
    from sb3_mwm.envs import DMC_TASKS

    unknown = sorted(set(tasks) - set(DMC_TASKS))
    if unknown:
        raise ValueError(f"Unknown DMC task(s) {unknown}; known: {', '.join(DMC_TASKS)}")
    check_overrides(
        common.get("algo", RunSpec.algo), common.get("preset"), "DMCWalkerWalk-v0", common.get("overrides", {})
    )
    common.setdefault("first_eval", common.get("eval_every", RunSpec.eval_every))
    return [
        RunSpec(env_id=f"DMC{task}-v0", task=f"DMC{task}-v0", seed=seed, budget=budget, **common)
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
