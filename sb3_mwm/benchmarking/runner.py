"""The resumable runner: one (task, seed) run, its lock and its checkpoints."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import pathlib
import platform
import shutil
import time

from sb3_mwm.benchmarking.protocol import EVAL_PROTOCOLS, _evaluate, eval_episode_seeds, resume_env_seed, train_env_seed
from sb3_mwm.benchmarking.records import _segment_record, _write_json, environment_record, read_result
from sb3_mwm.benchmarking.specs import RunSpec, algorithm_class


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
