"""Many runs in local worker processes or as Ray tasks, with a status line."""

from __future__ import annotations

import ctypes
import json
import os
import sys
import time

from sb3_mwm.benchmarking.records import read_result
from sb3_mwm.benchmarking.runner import RunLocked, run_one
from sb3_mwm.benchmarking.specs import RunSpec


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


def run_and_summarize(specs: list[RunSpec], args, **summary) -> str:
    """The benchmark scripts' closing step: run ``specs`` with the launcher arguments of
    :func:`~sb3_mwm.benchmarking.specs.add_run_arguments` in ``args``, then summarise the finished runs
    into ``args.out`` (``summary``: :func:`~sb3_mwm.benchmarking.summaries.summarize`'s options). A run
    another process holds stops the script with its message; nothing of it was touched."""
    from sb3_mwm.benchmarking.summaries import summarize

    try:
        results = run_all(specs, args.launcher, args.workers, args.ray_address, poll_seconds=args.poll)
    except RunLocked as error:
        raise SystemExit(str(error)) from error
    return summarize([r for r in results if r], args.out, **summary)
