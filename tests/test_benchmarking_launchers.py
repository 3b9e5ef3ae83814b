"""Launchers: status lines, locks, workers, collecting runs and the fair comparison's queues."""

import dataclasses
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import pytest

from sb3_mwm.benchmarking import RunSpec, run_one
from tests.benchmark_helpers import ROOT, tiny_reach_spec


def test_status_eta_counts_only_this_processs_steps(tmp_path, monkeypatch):
    from sb3_mwm.benchmarking import launchers as benchmarking

    specs = [
        RunSpec(env_id="MetaWorldReach-v2", task=f"t{i}", seed=0, budget=50_000, out=str(tmp_path)) for i in (0, 1)
    ]
    for spec, steps in zip(specs, (10_000, 5_000)):  # resumed: made by an earlier process
        spec.folder.mkdir(parents=True)
        (spec.folder / "progress.json").write_text(json.dumps({"policy_steps": steps}))
    running = {s.name for s in specs}
    now = 1_000.0
    monkeypatch.setattr(benchmarking.time, "time", lambda: now)
    start = sum(benchmarking._policy_steps(specs, set()).values())
    assert "ETA" not in benchmarking._status(specs, set(), running, 400.0, start)  # no step made yet
    (specs[0].folder / "progress.json").write_text(json.dumps({"policy_steps": 13_000}))
    status = benchmarking._status(specs, set(), running, 400.0, start)
    # 3 000 steps in 600 s: the 32 000 left take 6 400 s (counting the earlier 15 000 too would say 18 min).
    assert "18,000/50,000 policy steps | ETA 1.8 h" in status, status
    assert "t0_seed0: 13,000/25,000" in status and "t1_seed0: 5,000/25,000" in status


def _hold_lock(folder: pathlib.Path) -> subprocess.Popen:
    """Another process holding ``folder``'s run lock, as a second queue running that run would."""
    code = (
        "import sys, time, pathlib; from sb3_mwm.benchmarking import run_lock\n"
        "with run_lock(pathlib.Path(sys.argv[1])):\n    print('held', flush=True); time.sleep(600)"
    )
    holder = subprocess.Popen([sys.executable, "-c", code, str(folder)], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert holder.stdout.readline().strip() == "held"
    return holder


def test_a_run_held_by_another_process_is_refused_untouched_and_the_others_go_on(tmp_path):
    from sb3_mwm.benchmarking import RunLocked, run_all

    held, free = tiny_reach_spec(tmp_path, seed=0), tiny_reach_spec(tmp_path, seed=1, budget=300)
    holder = _hold_lock(held.folder)
    try:
        with pytest.raises(RunLocked, match=f"being run by pid {holder.pid} "):
            run_one(held)
        assert sorted(p.name for p in held.folder.iterdir()) == ["run.lock"]  # no record, model or replay
        # A launcher skips it, runs the rest, then names what it skipped.
        with pytest.raises(RunLocked, match=r"1 run\(s\) skipped, the others ran: .*seed0"):
            run_all([held, free], poll_seconds=0.1, print_fn=lambda _: None)
        assert json.loads((free.folder / "result.json").read_text())["finished"]
        assert not (held.folder / "result.json").exists()
    finally:
        holder.kill()
        holder.wait()
    # The kernel drops a killed holder's lock: nothing is left to clear by hand.
    assert run_one(dataclasses.replace(held, budget=300))["finished"]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
def test_a_killed_launcher_takes_its_workers_with_it(tmp_path):
    # A queue stopped with `kill` (no clean-up runs): its pool worker must not train on, orphaned, beside the
    # next queue resuming the same run. The worker writes its pid into the run's lock once it runs the run.
    spec = tiny_reach_spec(tmp_path, seed=0, budget=100_000)
    code = (
        "import pickle, sys; from sb3_mwm.benchmarking import run_all\n"
        "run_all([pickle.loads(bytes.fromhex(sys.argv[1]))], poll_seconds=0.2, print_fn=lambda _: None)"
    )
    import pickle

    launcher = subprocess.Popen([sys.executable, "-c", code, pickle.dumps(spec).hex()], cwd=ROOT)
    lock, worker = spec.folder / "run.lock", None
    try:
        deadline = time.time() + 120
        while worker is None and time.time() < deadline and launcher.poll() is None:
            text = lock.read_text() if lock.exists() else ""
            worker = int(text.split()[1]) if text.startswith("pid ") else None
            time.sleep(0.2)
        assert worker is not None and worker != launcher.pid, "the worker never took the run"
        launcher.send_signal(signal.SIGTERM)
        launcher.wait(timeout=30)
        deadline = time.time() + 30
        while time.time() < deadline and os.path.exists(f"/proc/{worker}") and _alive(worker):
            time.sleep(0.2)
        assert not _alive(worker), "the worker outlived its launcher"
    finally:
        launcher.kill()
        if worker is not None and _alive(worker):
            os.kill(worker, signal.SIGKILL)


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, dead but not yet reaped by its new parent, counts as gone)."""
    try:
        return pathlib.Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def test_collect_merges_the_segments_training_logs_and_copies_results(tmp_path):
    import csv

    from sb3_mwm.benchmarking import collect_runs, training_log

    run = tmp_path / "src" / "runs" / "mwm_metaworld_reach_seed0"
    segments = {  # segment 1 was killed after its 3 000 row; segment 2 resumed from the 2 500 checkpoint
        0: [{"time/total_timesteps": "1000", "rollout/success_rate": "0.0"}, {"time/total_timesteps": "2000"}],
        1: [],  # killed before its first row
        2: [{"time/total_timesteps": "3000", "train/kl": "0.5"}],
        3: [{"time/total_timesteps": "3000", "train/kl": "0.4"}, {"time/total_timesteps": "4000", "train/kl": "0.3"}],
    }
    for k, rows in segments.items():
        (run / "logs" / f"segment{k}").mkdir(parents=True)
        with open(run / "logs" / f"segment{k}" / "progress.csv", "w", newline="") as file:
            names = sorted({name for row in rows for name in row})
            writer = csv.DictWriter(file, names)
            if names:
                writer.writeheader()
            writer.writerows(rows)
    (run / "result.json").write_text(json.dumps({"task": "metaworld_reach", "steps": [2000]}))
    columns, rows = training_log(run)
    assert [row["time/total_timesteps"] for row in rows] == ["1000", "2000", "3000", "4000"]
    assert rows[2]["train/kl"] == "0.4" and set(columns) == {"time/total_timesteps", "rollout/success_rate", "train/kl"}
    assert collect_runs(tmp_path / "src", tmp_path / "out") == ["mwm_metaworld_reach_seed0"]
    copied = tmp_path / "out" / "runs" / "mwm_metaworld_reach_seed0"
    assert json.loads((copied / "result.json").read_text())["steps"] == [2000]
    with open(copied / "training_log.csv", newline="") as file:
        assert [row["train/kl"] for row in csv.DictReader(file)] == ["", "", "0.4", "0.3"]


def test_fair_restore_copies_only_finished_records(tmp_path):
    records, out = tmp_path / "records", tmp_path / "out"
    for run, finished in (("mwm_metaworld_reach_seed0", True), ("dreamerv2_metaworld_reach_seed0", False)):
        (records / run).mkdir(parents=True)
        (records / run / "result.json").write_text(json.dumps({"finished": finished, "steps": [10000]}))
        (records / run / "training_log.csv").write_text("step\n1\n")
    (out / "runs" / "kept").mkdir(parents=True)
    script = ROOT / "benchmarks" / "fair_cpu_restore.sh"
    env = {**os.environ, "RECORDS": str(records)}
    done = subprocess.run(["bash", str(script), str(out)], env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    copied = out / "runs" / "mwm_metaworld_reach_seed0"
    assert (copied / "result.json").read_text() == (records / copied.name / "result.json").read_text()
    assert (copied / "training_log.csv").exists()
    # A run in progress has no checkpoint here: it starts over, so its old record is not copied.
    assert not (out / "runs" / "dreamerv2_metaworld_reach_seed0").exists() and (out / "runs" / "kept").is_dir()
    (copied / "result.json").write_text("{}")  # a record already there is never replaced
    subprocess.run(["bash", str(script), str(out)], env=env, check=True, capture_output=True, timeout=60)
    assert (copied / "result.json").read_text() == "{}"


FAKE_RUNNER = """
import json, os, pathlib, sys, time
args = sys.argv[1:]
value = lambda flag: args[args.index(flag) + 1]
name = f"{value('--algo')}_metaworld_{value('--tasks').replace('-', '_')}_seed{value('--seeds')}"
folder = pathlib.Path(value("--out")) / "runs" / name
record = folder / "result.json"
if record.exists() and json.loads(record.read_text()).get("finished"):
    sys.exit(0)  # as the runner: a finished run returns at once
with open(pathlib.Path(value("--out")) / "ran.log", "a") as log:
    log.write(f"{time.time():.3f} start {name} {value('--threads')} {os.environ['OMP_NUM_THREADS']}\\n")
time.sleep(0.3)
record.write_text(json.dumps({"finished": True}))
"""


def _fake_fair_runner(tmp_path):
    """A code folder whose benchmarks/metaworld50.py is FAKE_RUNNER, and an output folder, for fair_cpu.sh."""
    if shutil.which("flock") is None or shutil.which("taskset") is None:
        pytest.skip("needs util-linux's flock and taskset")
    code, out = tmp_path / "code", tmp_path / "out"
    (code / "benchmarks").mkdir(parents=True)
    (code / "benchmarks" / "metaworld50.py").write_text(FAKE_RUNNER)
    return code, out


def test_two_fair_queues_over_both_methods_share_the_runs(tmp_path):
    # benchmarks/fair_cpu.sh `both` on two queues at once, with a stand-in runner: every run runs exactly
    # once, the one already started first, and a finished one not again.
    code, out = _fake_fair_runner(tmp_path)
    started = out / "runs" / "dreamerv2_metaworld_window_open_seed2"  # in progress: a checkpoint, not finished
    started.mkdir(parents=True)
    (started / "checkpoint.zip").write_bytes(b"")
    (started / "result.json").write_text(json.dumps({"finished": False}, indent=1))
    finished = out / "runs" / "mwm_metaworld_plate_slide_back_seed0"
    finished.mkdir(parents=True)
    (finished / "result.json").write_text(json.dumps({"finished": True}))
    script, env = ROOT / "benchmarks" / "fair_cpu.sh", {**os.environ, "CODE": str(code)}
    first = subprocess.Popen(["bash", str(script), "both", "0", str(out)], env=env, stdout=subprocess.PIPE, text=True)
    second = subprocess.Popen(["bash", str(script), "both", "0", str(out)], env=env, stdout=subprocess.PIPE, text=True)
    logs = [queue.communicate(timeout=120)[0] for queue in (first, second)]
    assert first.returncode == second.returncode == 0, logs
    ran = [line.split()[2] for line in sorted((out / "ran.log").read_text().splitlines())]
    tasks = ["plate_slide_back", "button_press_wall", "plate_slide_side", "window_open", "window_close"]
    expected = {f"{a}_metaworld_{t}_seed{s}" for a in ("mwm", "dreamerv2") for t in tasks for s in (0, 1, 2)}
    assert sorted(ran) == sorted(expected - {finished.name}) and len(set(ran)) == len(ran) == 29
    assert ran[0] == started.name
    assert "another queue holds it" in "".join(logs)
    assert {tuple(line.split()[3:]) for line in (out / "ran.log").read_text().splitlines()} == {("1", "1")}
    bad = subprocess.run(["bash", str(script), "dv2", "0", str(out)], env=env, capture_output=True, text=True)
    assert bad.returncode == 2 and "mwm, dreamerv2 or both" in bad.stderr


def test_one_fair_queue_on_two_threads_passes_them_to_every_run(tmp_path):
    # THREADS=2: one queue over both cores, each run with two torch threads (and OpenMP's count to match).
    code, out = _fake_fair_runner(tmp_path)
    for task in ("plate_slide_back", "button_press_wall", "plate_slide_side", "window_open", "window_close"):
        for seed in (0, 1):  # seeds 0 and 1 finished: the ten runs of seed 2 left
            for algo in ("mwm", "dreamerv2"):
                folder = out / "runs" / f"{algo}_metaworld_{task}_seed{seed}"
                folder.mkdir(parents=True)
                (folder / "result.json").write_text(json.dumps({"finished": True}))
    script = ROOT / "benchmarks" / "fair_cpu.sh"
    env = {**os.environ, "CODE": str(code), "THREADS": "2"}
    done = subprocess.run(["bash", str(script), "both", "0", str(out)], env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    ran = [line.split() for line in (out / "ran.log").read_text().splitlines()]
    assert len(ran) == 10 and {tuple(line[3:]) for line in ran} == {("2", "2")}
    for threads in ("0", "two", "-1"):
        command, bad_env = ["bash", str(script), "both", "0", str(out)], {**env, "THREADS": threads}
        bad = subprocess.run(command, env=bad_env, capture_output=True, text=True)
        assert bad.returncode == 2 and "THREADS is a number of torch threads" in bad.stderr
