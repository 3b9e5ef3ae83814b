"""rl-baselines3-zoo with MWM and DreamerV2 registered: the zoo's own commands, our hyperparameter files.

    python -m sb3_mwm.zoo train --algo mwm --env MetaWorldReach-v2 [-params preset:"'small'"] [-n 3000]
    python -m sb3_mwm.zoo enjoy --algo mwm --env MetaWorldReach-v2 -f logs --exp-id 1 -n 500
    python -m sb3_mwm.zoo record_video --algo mwm --env MetaWorldReach-v2 -f logs --exp-id 1 -n 250
    python -m sb3_mwm.zoo push_to_hub --algo mwm --env MetaWorldReach-v2 -f logs --exp-id 1 --repo-id you/mwm-reach

rl-zoo3 has no plugin system: outside algorithms join through its ``ALGOS`` table (as SBX does), and this
entry point fills it before handing the command line to the zoo. ``train`` reads
``sb3_mwm/hyperparams/<algo>.yml`` unless ``--conf-file`` names another: an entry for every Meta-World and
DMC id with the paper's preset and budget (in policy steps), ``MWMPolicy`` / ``DreamerV2Policy`` and
``monitor_kwargs`` that log ``is_success``. ``-params preset:"'small'"`` selects the CPU-sized preset, and
any config field goes the same way (``-params batch_size:16``). ``push_to_hub`` is ours
(:func:`sb3_mwm.hub.package_to_hub`): everything is written to disk before the upload, which the zoo's
own version starts with. Needs ``pip install 'sb3-mwm[zoo]'``.
"""

from __future__ import annotations

import argparse
import pathlib
import runpy
import sys

HYPERPARAMS_DIR = pathlib.Path(__file__).parent / "hyperparams"
ZOO_ALGOS = ("mwm", "dreamerv2")
COMMANDS = ("train", "enjoy", "record_video", "push_to_hub")
DMC_BUDGET = 500_000
"""Env steps of a DMC run (the paper's DMC curves)."""


def _zoo():
    try:
        import rl_zoo3.utils
    except ImportError as error:
        raise SystemExit("sb3_mwm.zoo needs rl-zoo3: pip install 'sb3-mwm[zoo]'") from error
    return rl_zoo3.utils


def register() -> dict:
    """Add ``mwm`` and ``dreamerv2`` to rl-zoo3's ``ALGOS`` table (idempotent); returns the table."""
    from sb3_mwm import ALGORITHMS  # registers the envs too

    algos = _zoo().ALGOS
    algos.update(ALGORITHMS)
    return algos


def hyperparams(algo: str) -> dict[str, dict]:
    """The zoo's entries for ``algo``: {env id: hyperparameters} for every Meta-World and DMC id."""
    from sb3_mwm.envs import METAWORLD_BUDGETS, METAWORLD_TASKS, registered_ids
    from sb3_mwm.envs import metaworld_env_id as env_id

    if algo not in ZOO_ALGOS:
        raise ValueError(f"algo must be one of {ZOO_ALGOS}, got {algo!r}")
    from sb3_mwm import ALGORITHMS

    policy = ALGORITHMS[algo].default_policy
    entries = {}
    for task in METAWORLD_TASKS:  # budgets in env steps, action repeat 2: n_timesteps counts policy steps
        entries[env_id(task)] = {
            "policy": policy,
            "preset": "metaworld",
            "n_timesteps": METAWORLD_BUDGETS[task] // 2,
            "monitor_kwargs": "dict(info_keywords=('is_success',))",
        }
    for dmc_id in registered_ids()["dmc"]:
        entries[dmc_id] = {"policy": policy, "preset": "dmc", "n_timesteps": DMC_BUDGET // 2}
    return entries


def hyperparams_yaml(algo: str) -> str:
    """``hyperparams/<algo>.yml`` as shipped: :func:`hyperparams` in the zoo's format."""
    import yaml

    header = (
        f"# rl-zoo3 hyperparameters of sb3-mwm's {algo} (python -m sb3_mwm.zoo train --algo {algo} --env ID).\n"
        "# Written by sb3_mwm.zoo.hyperparams_yaml; the paper's presets and budgets (n_timesteps: policy steps,\n"
        "# action repeat 2). The CPU-sized preset: -params preset:\"'small'\"; any MWMConfig field likewise.\n"
    )
    return header + yaml.safe_dump(hyperparams(algo), sort_keys=False)


def _default_conf(argv: list[str]) -> list[str]:
    """``--conf-file`` of our yml for the ``--algo`` given, unless the command line names one."""
    if any(arg in ("--conf-file", "-conf", "--conf") or arg.startswith("--conf-file=") for arg in argv):
        return argv
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--algo", default=None)
    algo = parser.parse_known_args(argv)[0].algo
    if algo in ZOO_ALGOS:
        return [*argv, "--conf-file", str(HYPERPARAMS_DIR / f"{algo}.yml")]
    return argv


def push_zoo_model(argv: list[str]) -> None:
    """``python -m sb3_mwm.zoo push_to_hub``: package and upload a model the zoo trained (its folder layout)."""
    from sb3_mwm.hub import HubUploadError, package, upload

    parser = argparse.ArgumentParser(prog="python -m sb3_mwm.zoo push_to_hub")
    parser.add_argument("--algo", required=True, choices=list(ZOO_ALGOS))
    parser.add_argument("--env", required=True)
    parser.add_argument("-f", "--folder", default="logs", help="the zoo's log folder")
    parser.add_argument("--exp-id", type=int, default=0, help="0: the latest run")
    parser.add_argument("--repo-id", required=True, help="user_or_org/name")
    parser.add_argument("--local-dir", default="hub")
    parser.add_argument("--n-eval-episodes", type=int, default=10)
    parser.add_argument("--video-episodes", type=int, default=1)
    parser.add_argument("--token", default=None)
    algos = register()
    from rl_zoo3.utils import StoreDict, get_latest_run_id

    parser.add_argument(
        "--env-kwargs", nargs="+", action=StoreDict, help="env arguments (default: those the run trained with)"
    )
    args = parser.parse_args(argv)

    log_path = pathlib.Path(args.folder) / args.algo
    exp_id = args.exp_id or get_latest_run_id(str(log_path), args.env)
    run = log_path / f"{args.env}_{exp_id}"
    path = run / f"{args.env}.zip"
    if not path.exists():
        raise SystemExit(f"No zoo model at {path} (train it with `python -m sb3_mwm.zoo train`)")
    import gymnasium as gym
    import yaml

    kwargs = {}
    saved_args = run / args.env / "args.yml"
    if saved_args.exists():  # the zoo's record of the run: evaluate with the env arguments it trained with
        kwargs = yaml.load(saved_args.read_text(), Loader=yaml.UnsafeLoader).get("env_kwargs") or {}
    kwargs.update(args.env_kwargs or {})
    env = gym.make(args.env, render_mode="rgb_array", **kwargs)
    model = algos[args.algo].load(path, env=env)
    folder = package(
        model,
        args.env,
        args.repo_id,
        args.local_dir,
        model_name=f"{args.algo}-{args.env}",
        eval_env=env,
        n_eval_episodes=args.n_eval_episodes,
        video_episodes=args.video_episodes,
    )
    print(f"Packaged {path} into {folder}")
    try:
        url = upload(folder, args.repo_id, args.token)
    except HubUploadError as error:
        raise SystemExit(str(error)) from None
    print(f"Uploaded: {url}")


def main(argv: list[str] | None = None) -> None:
    """``python -m sb3_mwm.zoo COMMAND ARGS``: the zoo's ``train``, ``enjoy``, ``record_video``, or our
    ``push_to_hub``, with ``mwm`` and ``dreamerv2`` registered."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        raise SystemExit(f"usage: python -m sb3_mwm.zoo {{{','.join(COMMANDS)}}} [zoo arguments]")
    command, rest = argv[0], argv[1:]
    register()
    if command == "push_to_hub":
        push_zoo_model(rest)
        return
    if command == "train":
        rest = _default_conf(rest)
    module = {"train": "rl_zoo3.train", "enjoy": "rl_zoo3.enjoy", "record_video": "rl_zoo3.record_video"}[command]
    saved = sys.argv
    sys.argv = [f"sb3_mwm.zoo {command}", *rest]
    try:
        if command == "record_video":  # a script: its code lives under ``if __name__ == "__main__"``
            runpy.run_module(module, run_name="__main__")
        else:
            getattr(__import__(module, fromlist=[command]), command)()
    finally:
        sys.argv = saved


if __name__ == "__main__":
    main()
