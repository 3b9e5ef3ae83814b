"""The benchmark machinery: the paper's numbers from the reference file, a smoke run, resumption."""

import dataclasses
import json
import math
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time
import zipfile

import pytest
import torch

from sb3_mwm.benchmarking import RunSpec, budget_groups, headline, load_reference, per_task_scores, run_one
from sb3_mwm.common.precision import native_bf16

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "metaworld50.py"
# A minimal budget: 50-step episodes, evaluations at 300, 500, 700 and 900 env steps, 1 episode each.
SMOKE = [
    "--tasks", "reach", "--seeds", "0", "--preset", "tiny", "--fast-render", "--budget-scale", "0.0018",
    "--first-eval", "300", "--eval-every", "200", "--eval-episodes", "1", "--checkpoint-every", "1", "--poll", "1",
    "--env-kwarg", "episode_length=50", "-c", "learning_starts=100", "-c", "ae_init_updates=5",
    "-c", "train_every=5", "-c", "batch_length=8", "-c", "batch_size=4",
]  # fmt: skip


def test_reference_aggregation_gives_the_papers_numbers():
    reference = load_reference()
    assert len(reference) == 500
    table = headline(per_task_scores(reference))
    assert round(100 * table["mwm"]["all"], 1) == 81.7 and round(100 * table["dreamerv2"]["all"], 1) == 67.9
    expected = {"500K": (0.961, 0.930), "1M": (0.664, 0.470), "2M": (0.679, 0.161), "3M": (0.513, 0.355)}
    for group, (mwm, dreamer) in expected.items():
        assert round(table["mwm"][group], 3) == mwm and round(table["dreamerv2"][group], 3) == dreamer
    assert [len(keys) for keys in budget_groups().values()] == [28, 11, 6, 5]


def test_reference_only_prints_the_headline():
    out = subprocess.run([sys.executable, str(SCRIPT), "--reference-only"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "81.7%" in out.stdout and "67.9%" in out.stdout and "0.679" in out.stdout


def test_eval_points_follow_the_papers_schedule():
    spec = RunSpec(env_id="MetaWorldReach-v2", task="metaworld_reach", seed=0, budget=500_000)
    points = spec.eval_points()
    assert len(points) == 25 and points[0] == 5_000 and points[-1] == 245_000  # 10K, 30K, ..., 490K env steps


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


def _run(out, *extra, **kwargs):
    env = {**os.environ, "MUJOCO_GL": "egl"}
    return subprocess.Popen([sys.executable, str(SCRIPT), *SMOKE, "--out", str(out), *extra], env=env, **kwargs)


def test_smoke_run_writes_results_summary_and_plot(tmp_path):
    process = _run(tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    output, _ = process.communicate(timeout=600)
    assert process.returncode == 0, output
    result = json.loads((tmp_path / "runs" / "mwm_metaworld_reach_seed0" / "result.json").read_text())
    assert {"task", "seed", "method", "steps", "success_rates"} <= set(result)
    assert result["task"] == "metaworld_reach" and result["method"] == "mwm" and result["finished"]
    assert result["steps"] == [300, 500, 700, 900] and len(result["success_rates"]) == 4
    assert result["versions"]["metaworld"] == "3.1.1" and result["preset"] == "tiny" and result["device"] == "cpu"
    assert result["cpu_model"] and isinstance(result["native_bf16"], bool) and result["amp"] == "none"
    assert result["torch_threads"] >= 1  # the worker's, as timings on a CPU depend on it
    assert result["seconds"] > 0
    assert result["command"] == " ".join(["python", "benchmarks/metaworld50.py", *SMOKE, "--out", str(tmp_path)])
    assert (tmp_path / "runs" / "mwm_metaworld_reach_seed0" / "logs" / "segment0" / "progress.csv").exists()
    summary = (tmp_path / "summary.csv").read_text().splitlines()
    assert summary[0] == "task,ours_mwm,paper_mwm,paper_dreamerv2" and summary[1].startswith("metaworld_reach,")
    assert "| metaworld_reach |" in (tmp_path / "summary.md").read_text()
    assert (tmp_path / "curves.png").stat().st_size > 10_000
    assert "runs done 1 / running 0 / queued 0" in output
    # A finished run is skipped when the benchmark is started again.
    again = _run(tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    output, _ = again.communicate(timeout=300)
    assert (
        again.returncode == 0
        and json.loads((tmp_path / "runs" / "mwm_metaworld_reach_seed0" / "result.json").read_text()) == result
    )


def test_points_table_reads_short_runs_point_by_point():
    from sb3_mwm.benchmarking import points_table

    runs = [
        {"task": "metaworld_window_close", "method": "mwm", "seed": seed, "steps": [10_000, 30_000, 50_000],
         "success_rates": rates, "seconds": 5400.0, "amp": "bf16"}
        for seed, rates in ((0, [0.0, 0.6, 1.0]), (1, [0.0, 0.4, 0.8]))
    ]  # fmt: skip
    lines = points_table(runs, load_reference())
    assert "| 10K | 30K | 50K | paper MWM | paper DreamerV2 | minutes per run | precision |" in lines[2]
    row = lines[-1]
    assert row.startswith("| window-close | mwm | 2 | 0.00 (0.00 / 0.00) | 0.50 (0.60 / 0.40) | 0.90 (1.00 / 0.80) |")
    assert row.endswith("| 1.00 | 0.90 | 90 / 90 | bf16 |")  # the authors' means at 50K env steps
    # Precision per seed, in the minutes' order, where the seeds differ.
    runs[0]["amp"], runs[1]["amp"], runs[0]["seconds"] = "none", "bf16", 9000.0
    assert points_table(runs, load_reference())[-1].endswith("| 150 / 90 | none / bf16 |")
    # A run collected mid-run counts as running, its minutes so far.
    runs[0]["finished"], runs[1]["finished"], runs[1]["seconds"] = True, False, 120.0
    row = points_table(runs, load_reference())[-1]
    assert row.startswith("| window-close | mwm | 2 (1 running) |") and "| 150 / 2 so far |" in row


def test_paper_curves_are_cut_at_each_tasks_last_evaluated_step():
    from sb3_mwm.benchmarking import clip_reference, task_last_steps

    runs = [
        {"task": "metaworld_window_close", "steps": [10_000, 30_000]},
        {"task": "metaworld_window_close", "steps": [10_000, 30_000, 50_000]},
        {"task": "metaworld_reach", "steps": []},  # just started: no evaluation point yet
    ]
    last = task_last_steps(runs)
    assert last == {"metaworld_window_close": 50_000}
    clipped = clip_reference(load_reference(), last)
    assert {r["task"] for r in clipped} == {"metaworld_window_close"}  # reach gets no paper curve nor score
    for record in clipped:
        assert record["steps"] == [10_000, 30_000, 50_000] and len(record["success_rates"]) == 3


def test_summary_means_compare_methods_on_the_same_tasks(tmp_path):
    from sb3_mwm.benchmarking import summarize

    def run(task, method, seed, rates, commit):
        return {"task": task, "method": method, "seed": seed, "steps": [10_000, 50_000], "success_rates": rates,
                "git_commit": commit, "preset": "small", "device_name": "cpu"}  # fmt: skip

    runs = [  # DreamerV2 has not run on reach yet
        run("metaworld_window_close", "mwm", 0, [0.0, 0.8], "a" * 40),
        run("metaworld_reach", "mwm", 0, [0.0, 0.2], "b" * 40),
        run("metaworld_window_close", "dreamerv2", 0, [0.0, 0.4], "b" * 40),
    ]
    markdown = summarize(runs, tmp_path)
    rows = dict(line.split(",", 1) for line in (tmp_path / "summary.csv").read_text().splitlines())
    # The means are over window-close only, the task both methods have: not 0.2 against 0.25.
    overall = [float(v) for v in rows["all (1 of 2 tasks: those with every column)"].split(",")]
    assert overall == [float(v) for v in rows["metaworld_window_close"].split(",")] and overall[:2] == [0.2, 0.4]
    assert "| metaworld_reach | — | 0.100 |" in markdown  # no DreamerV2 run: a dash, not "nan"
    assert "commit aaaaaaa / bbbbbbb" in markdown
    # A resumed run names every segment's commit, marked where its work tree had uncommitted changes.
    runs[0]["segments"] = [{"git_commit": "a" * 40, "git_dirty": False}, {"git_commit": "c" * 40, "git_dirty": True}]
    assert "commit aaaaaaa / ccccccc (uncommitted changes) / bbbbbbb," in summarize(runs, tmp_path)
    # Success is 0 until a policy finishes the task: the returns' table beside it says whether it gets closer.
    runs[0]["returns"] = [92.0, 1345.4]
    assert "| window-close | mwm | 1 | 92 (92) | 1345 (1345) | — | — |" in summarize(runs, tmp_path)
    # Returns have no paper columns: the means are still over the tasks every method has.
    for record in runs:
        record["returns"] = [10 * v for v in record["success_rates"]]
    summarize(runs, tmp_path / "returns", metric="returns", reference=[])
    rows = dict(line.split(",", 1) for line in (tmp_path / "returns" / "summary.csv").read_text().splitlines())
    assert rows["all (1 of 2 tasks: those with every column)"] == "2.0000,4.0000,nan,nan"


def test_curves_legend_names_every_method_of_every_panel(tmp_path):
    from sb3_mwm.benchmarking import plot_curves

    runs = [  # DreamerV2 has run on window-close only, after MWM on both tasks
        {"task": "metaworld_coffee_button", "method": "mwm", "steps": [10_000, 30_000], "success_rates": [0.0, 0.5]},
        {"task": "metaworld_window_close", "method": "mwm", "steps": [10_000, 30_000], "success_rates": [0.0, 0.8]},
        {"task": "metaworld_window_close", "method": "dreamerv2", "steps": [10_000], "success_rates": [0.0]},
    ]
    labels = plot_curves(runs, load_reference(), tmp_path / "curves.png")
    assert labels == ["ours dreamerv2", "ours mwm", "paper dreamerv2", "paper mwm"]
    assert (tmp_path / "curves.png").stat().st_size > 10_000


def test_summary_only_tabulates_the_results_already_there(tmp_path, monkeypatch, capsys):
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    import metaworld50

    for seed, rates in ((0, [0.0, 1.0]), (1, [0.0, 0.6])):
        folder = tmp_path / "runs" / f"mwm_metaworld_window_close_seed{seed}"
        folder.mkdir(parents=True)
        record = {"task": "metaworld_window_close", "method": "mwm", "seed": seed, "steps": [10_000, 50_000]}
        record.update(success_rates=rates, returns=[0.0, 1.0], seconds=60.0, amp="bf16", preset="small")
        (folder / "result.json").write_text(json.dumps(record))
    metaworld50.main(["--summary-only", "--out", str(tmp_path)])
    summary = (tmp_path / "summary.md").read_text()
    assert (
        "| window-close | mwm | 2 | 0.00 (0.00 / 0.00) | 0.80 (1.00 / 0.60) | 1.00 | 0.90 | 1 / 1 | bf16 |" in summary
    )
    assert (tmp_path / "curves.png").exists() and "window-close" in capsys.readouterr().out
    # The final-score table sets a 50K-step run against the paper's curves cut at 50K (its 10K / 30K / 50K
    # points: 0.58 for MWM, 0.55 for DreamerV2 over the five seeds), not against its 500K score.
    rows = dict(line.split(",", 1) for line in (tmp_path / "summary.csv").read_text().splitlines())
    assert rows["metaworld_window_close"] == "0.4000,0.5800,0.5467"
    assert "cut at the runs' last step" in summary
    # The folder's page, from the records alone: setup, the last point per seed beside the paper's, the rebuild.
    page = (tmp_path / "README.md").read_text()
    assert len(page.splitlines()) <= 60 and page.startswith("# Meta-World: MWM `small`")
    assert "Preset `small`; 50K env steps; seeds 0, 1 (2 runs); evaluated every 40K env steps" in page
    assert "| window-close | 1.0 / 0.6 | 1.00 / 0.90 |" in page and "![learning curves](curves.png)" in page
    assert f"--summary-only --out {tmp_path}`" in page
    with pytest.raises(SystemExit, match="no runs"):
        metaworld50.main(["--summary-only", "--out", str(tmp_path / "empty")])


def test_killed_run_resumes_from_its_checkpoint(tmp_path):
    run = tmp_path / "runs" / "mwm_metaworld_reach_seed0"
    process = _run(tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 600
    while time.time() < deadline:
        if (run / "result.json").exists() and (run / "checkpoint.zip").exists():
            first = json.loads((run / "result.json").read_text())
            if len(first["steps"]) >= 1:
                break
        time.sleep(0.5)
    else:
        pytest.fail("no checkpoint within 10 minutes")
    os.killpg(process.pid, signal.SIGKILL)  # a killed job: the worker dies with it
    process.wait()
    partial = json.loads((run / "result.json").read_text())
    assert not partial["finished"]
    resumed = _run(tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    output, _ = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, output
    final = json.loads((run / "result.json").read_text())
    assert final["finished"] and final["steps"] == [300, 500, 700, 900]
    n = len(partial["steps"])
    assert final["success_rates"][:n] == partial["success_rates"] and final["steps"][:n] == partial["steps"]


def test_run_in_progress_resumed_with_a_larger_budget_records_it(tmp_path):
    spec = _tiny_reach_spec(tmp_path, seed=2)
    first = run_one(spec, max_points=1)
    assert first["steps"] == [300] and first["budget"] == 500
    final = run_one(dataclasses.replace(spec, budget=700))  # the queue restarted to run longer
    assert final["steps"] == [300, 500, 700] and final["finished"]
    assert final["budget"] == 700 and final["budgets"] == [500, 700]
    assert final["segments"][-1]["budget"] == 700 and final["segments"][-1]["buffer_size"] == 350 + 1000
    assert final["segments"][-1]["torch_threads"] >= 1
    assert _open_files_under(spec.folder) == []  # each segment's progress.csv closed with its run


def _open_files_under(folder) -> list[str]:
    """Files under ``folder`` this process holds open (Linux's /proc; skips the test elsewhere)."""
    fds = pathlib.Path("/proc/self/fd")
    if not fds.is_dir():
        pytest.skip("needs /proc/self/fd")
    root = str(pathlib.Path(folder).resolve())
    targets = []
    for fd in fds.iterdir():
        try:
            targets.append(os.readlink(fd))
        except OSError:  # closed while listing (the listing's own descriptor)
            continue
    return sorted(t for t in targets if t.startswith(root + os.sep))


def _tiny_reach_spec(tmp_path, seed: int, **fields) -> RunSpec:
    """A run of two evaluation points (300 and 500 env steps) on 50-step reach episodes, tiny sizes."""
    overrides = {"learning_starts": 100, "ae_init_updates": 3, "train_every": 5, "batch_length": 8, "batch_size": 4}
    defaults = dict(
        env_id="MetaWorldReach-v2",
        task="metaworld_reach",
        preset="tiny",
        out=str(tmp_path),
        budget=500,
        first_eval=300,
        eval_every=200,
        eval_episodes=1,
        checkpoint_every=1,
        fast_render=True,
        env_kwargs={"episode_length": 50},
    )
    return RunSpec(seed=seed, **{**defaults, **fields, "overrides": {**overrides, **fields.get("overrides", {})}})


@pytest.mark.parametrize("keep_replay", [False, True])
def test_run_one_stops_and_continues(tmp_path, keep_replay):
    spec = _tiny_reach_spec(tmp_path, seed=1, keep_replay=keep_replay)
    first = run_one(spec, max_points=1)
    assert first["steps"] == [300] and not first["finished"]
    final = run_one(spec)
    assert final["steps"] == [300, 500] and final["finished"]
    assert (spec.folder / "checkpoint.zip").exists()
    # The final model stays; its replay only when asked (to resume the run to a larger budget).
    assert (spec.folder / "replay" / "meta.json").exists() == keep_replay
    longer = dataclasses.replace(spec, budget=700)  # the fair comparison's rule: resume to a larger budget
    if not keep_replay:
        with pytest.raises(RuntimeError, match="without keep_replay"):
            run_one(longer)
        # Only the record left (copied onto a new machine): the finished record is kept, not started over.
        (spec.folder / "checkpoint.zip").unlink()
        record = (spec.folder / "result.json").read_text()
        with pytest.raises(RuntimeError, match="neither its checkpoint nor its replay"):
            run_one(longer)
        assert (spec.folder / "result.json").read_text() == record
        assert run_one(spec)["finished"]  # at its own budget the record alone says the run is done
        return

    def replay_rows(budget: int) -> list[int]:  # every policy step of the run, plus each episode's first frame
        steps = budget // spec.action_repeat
        return [steps + steps // spec.env_kwargs["episode_length"]]

    meta = json.loads((spec.folder / "replay" / "meta.json").read_text())
    assert meta["count"] == replay_rows(500) and meta["capacity"] == 250 + 1000  # sized to the budget
    extended = run_one(longer)
    assert extended["steps"] == [300, 500, 700] and extended["finished"]
    assert extended["budget"] == 700 and extended["budgets"] == [500, 700]
    assert extended["segments"][-1]["budget"] == 700 and extended["segments"][-1]["policy_steps"] == 250
    meta = json.loads((spec.folder / "replay" / "meta.json").read_text())
    assert meta["count"] == replay_rows(700) and meta["capacity"] == 350 + 1000  # grown to the new budget
    assert run_one(longer) == extended  # finished at the larger budget: nothing more to do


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

    held, free = _tiny_reach_spec(tmp_path, seed=0), _tiny_reach_spec(tmp_path, seed=1, budget=300)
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
    spec = _tiny_reach_spec(tmp_path, seed=0, budget=100_000)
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


def test_diagnose_reads_each_model_on_each_runs_episodes(tmp_path, monkeypatch):
    # benchmarks/diagnose.py on two finished tiny runs that kept their replays: 2 models x 2 runs' episodes.
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    import diagnose

    specs = [
        _tiny_reach_spec(tmp_path, seed=0, algo=algo, budget=300, keep_replay=True) for algo in ("mwm", "dreamerv2")
    ]
    for spec in specs:
        run_one(spec)
    folders = [str(spec.folder) for spec in specs]
    out = tmp_path / "diagnostics"
    records = diagnose.main([*folders, "--episodes", "2", "--out", str(out)])
    assert [(r["model"], r["episodes_of"]) for r in records] == [
        (a.name, b.name) for a in (specs[0].folder, specs[1].folder) for b in (specs[0].folder, specs[1].folder)
    ]
    assert all(r["steps"] == 2 * 51 and r["model_steps"] == 150 for r in records)  # 50 steps + the first frame
    lines = (out / "diagnostics.md").read_text().splitlines()
    assert lines[0] == f"Runs: `{specs[0].name}`, `{specs[1].name}`."
    rows = [line.split(" | ")[:2] for line in lines[4:]]  # runs named by their method in the table
    assert rows == [
        ["| mwm (0K)", "mwm"],
        ["| mwm (0K)", "dreamerv2"],
        ["| dreamerv2 (0K)", "mwm"],
        ["| dreamerv2 (0K)", "dreamerv2"],
    ]
    record = json.loads((out / "diagnostics.json").read_text())
    assert record["command"].startswith("python benchmarks/diagnose.py") and record["cpu_model"]
    assert len(record["results"]) == 4 and (out / "diagnostics.png").stat().st_size > 0
    # reward_probe.py: the world model alone goes on with other loss weights; the run's files stay as they were.
    import reward_probe

    checkpoint = (specs[0].folder / "checkpoint.zip").read_bytes()
    probe = ["--updates", "3", "--every", "2", "--episodes", "2"]
    control = reward_probe.main([folders[0], "--out", str(tmp_path / "control.json"), *probe])
    weighted = reward_probe.main([folders[0], "--out", str(tmp_path / "x10.json"), *probe, "-c", "reward_scale=10"])
    assert [p["updates"] for p in weighted["points"]] == [0, 2, 3] and weighted["changes"] == {"reward_scale": 10}
    assert weighted["points"][0] == control["points"][0]  # the same model and episodes before the first update
    assert weighted["points"][1]["reward_r2"] != control["points"][1]["reward_r2"]  # the weight was applied
    assert all(math.isfinite(p["reward_r2_symlog"]) for p in weighted["points"]) and weighted["run_policy_steps"] == 150
    assert json.loads((tmp_path / "x10.json").read_text())["command"].startswith("python benchmarks/reward_probe.py")
    assert (specs[0].folder / "checkpoint.zip").read_bytes() == checkpoint
    with pytest.raises(SystemExit, match="may change"):
        reward_probe.main([folders[0], "--out", str(tmp_path / "bad.json"), "-c", "batch_size=2"])
    shutil.rmtree(specs[1].folder / "replay")
    with pytest.raises(SystemExit, match="no saved replay"):
        diagnose.main([*folders, "--out", str(out)])
    with pytest.raises(SystemExit, match="no saved replay"):
        reward_probe.main([folders[1], "--out", str(tmp_path / "bad.json")])


def test_metaworld_specs_use_the_papers_budgets():
    from sb3_mwm.benchmarking import metaworld_specs

    specs = metaworld_specs(["push", "reach"], [0, 1], algo="dreamerv2", first_eval=10_000)
    assert [(s.task, s.seed, s.budget) for s in specs] == [
        ("metaworld_push", 0, 2_000_000),
        ("metaworld_push", 1, 2_000_000),
        ("metaworld_reach", 0, 500_000),
        ("metaworld_reach", 1, 500_000),
    ]
    assert specs[0].env_id == "MetaWorldPush-v2" and specs[0].name == "dreamerv2_metaworld_push_seed0"
    assert metaworld_specs(["reach"], [0], budget_scale=0.01)[0].budget == 10_000  # never below the first eval
    with pytest.raises(ValueError, match="Unknown Meta-World task"):
        metaworld_specs(["pusj"], [0])


def test_a_bad_config_option_stops_a_script_before_any_run_starts(tmp_path, monkeypatch):
    from sb3_mwm.benchmarking import check_overrides, metaworld_specs

    # Config fields and the algorithm's own arguments pass; unknown names and bad values are errors naming them.
    check_overrides("mwm", "small", "MetaWorldReach-v2", {"autoencoder_from": "m.zip", "batch_size": 8})
    with pytest.raises(ValueError, match=r"Unknown MWM option\(s\) \['bad_opt'\].*argument of MWM: .*autoencoder_from"):
        metaworld_specs(["reach"], [0], algo="mwm", preset="small", overrides={"bad_opt": 1})
    with pytest.raises(ValueError, match=r"\['autoencoder_from'\]"):  # MWM's argument, not DreamerV2's
        metaworld_specs(["reach"], [0], algo="dreamerv2", overrides={"autoencoder_from": "m.zip"})
    with pytest.raises(ValueError, match="batch_size must be >= 1"):
        metaworld_specs(["reach"], [0], overrides={"batch_size": 0})
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    import dmc
    import metaworld50

    common = ["--seeds", "0", "--preset", "tiny", "--out", str(tmp_path)]
    with pytest.raises(SystemExit, match="mask_ratio must be in"):
        metaworld50.main(["--tasks", "reach", *common, "-c", "mask_ratio=1.5"])
    with pytest.raises(SystemExit, match="horizon must be an integer"):
        dmc.main(["--tasks", "WalkerWalk", *common, "-c", "horizon=2.5"])
    assert not any(tmp_path.iterdir())  # no run started


@pytest.fixture
def throughput(monkeypatch):
    """``benchmarks/throughput.py`` as a module."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    import throughput

    return throughput


def test_throughput_warm_up_runs_until_the_heap_stops_growing(throughput, monkeypatch):
    class Model:
        """Each iteration faults in the next count of pages."""

        def __init__(self, pages):
            self.pages, self.faults, self.iterations = list(pages), 0, 0

        def _train_iteration(self, timings):
            self.faults += self.pages[self.iterations]
            self.iterations += 1

    for pages, minimum, maximum, expected in [
        ([500_000, 80_000, 100, 0, 0], 1, 10, 3),  # the third iteration grew the heap by < 16 MiB
        ([100, 0, 0], 2, 10, 2),  # at least ``minimum``
        ([500_000] * 5, 1, 4, 4),  # at most ``maximum``
    ]:
        model = Model(pages)
        monkeypatch.setattr(throughput, "_minor_faults", lambda model=model: model.faults)
        assert throughput.warm_up([model], minimum, maximum) == expected == model.iterations


def test_throughput_benchmark_writes_its_table_and_json(throughput, tmp_path, capsys):
    out = tmp_path / "throughput.json"
    throughput.main(
        ["--preset", "tiny", "--iterations", "1", "--episodes", "2", "--episode-length", "40", "--json", str(out)]
        + ["--ceiling-size", "256"]
    )
    report = json.loads(out.read_text())
    for algo in ("mwm", "dreamerv2"):
        result = report[algo]
        for key in ("iteration_ms", "wm_ms", "ac_ms", "tflop_per_iteration", "fraction_of_ceiling", "peak_mem_mb"):
            assert result[key] > 0, (algo, key)
        # The parts are timed inside the iteration, so they cannot exceed it.
        assert result["ae_ms"] + result["wm_ms"] + result["ac_ms"] <= result["iteration_ms"] * 1.01
        assert result["update_hours_per_500k_env_steps"] == pytest.approx(
            500_000 / 2 / 2 * result["iteration_ms"] / 1000 / 3600  # tiny preset: an iteration every 2 steps
        )
    assert report["mwm"]["ae_ms"] > 0 and report["dreamerv2"]["ae_ms"] == 0
    for algo in ("mwm", "dreamerv2"):
        assert 1 <= report[algo]["warmup_iterations"] <= 10 and report[algo]["minor_faults_per_iteration"] >= 0
        assert report[algo]["iteration_ms"] == report[algo]["iteration_ms_per_round"][0]
    assert report["mwm"]["tflop_per_iteration"] > report["dreamerv2"]["tflop_per_iteration"] * 0.5
    assert report["mwm_over_dreamerv2"] > 0 and "torch" in report["versions"] and report["matmul_gflops"] > 0
    assert "MWM / DreamerV2 iteration time" in capsys.readouterr().out


def test_throughput_benchmark_compares_precisions_in_one_process(throughput, tmp_path, capsys):
    out = tmp_path / "throughput.json"
    throughput.main(
        ["--preset", "tiny", "--algos", "mwm", "--amp", "none", "bf16", "--iterations", "2", "--episodes", "2"]
        + ["--episode-length", "40", "--json", str(out), "--ceiling-size", "256"]
    )
    report = json.loads(out.read_text())
    assert set(report["runs"]) == {"none", "bf16"} and report["runs"]["bf16"]["amp"] == "bf16"
    fp32, bf16 = report["runs"]["none"]["mwm"], report["runs"]["bf16"]["mwm"]
    assert len(fp32["iteration_ms_per_round"]) == len(bf16["iteration_ms_per_round"]) == 2
    assert report["speedup_over_fp32"]["bf16"]["mwm"] == pytest.approx(fp32["iteration_ms"] / bf16["iteration_ms"])
    assert "bf16 over fp32: mwm" in capsys.readouterr().out
    assert "torch" in report["versions"]


def test_throughput_counts_the_fused_inference_vits_flops(throughput):
    """FlopCounterMode skips ops it has no formula for: the fused oneDNN ViT must count as the eager one."""
    from torch.utils.flop_counter import FlopCounterMode

    from sb3_mwm.common.layers import ViT

    vit = ViT(32, 2, 2)
    x = torch.randn(3, 17, 32)
    counts = []
    with torch.no_grad():
        vit(x)  # the first fused call probes oneDNN once (96 FLOPs of its own)
    for fused in (True, False):
        vit.fused_inference = fused
        with torch.no_grad(), FlopCounterMode(display=False) as counter:
            vit(x)
        counts.append(counter.get_total_flops())
    linear = 2 * 3 * 17 * 2 * (32 * 96 + 32 * 32 + 2 * 32 * 128)  # qkv, proj, fc1, fc2 in 2 blocks
    assert counts[0] == counts[1] >= linear  # (the rest is attention, counted by the benchmark's formulas)


def test_throughput_counts_every_attention_paths_products(throughput):
    """Fp32 attention (CPU flash kernel) and the bf16 path (bmm, in-place baddbmm_) count the same FLOPs.

    FlopCounterMode counts ops without a formula as zero: the benchmark registers the ones it skips.
    """
    from torch.utils.flop_counter import FlopCounterMode

    from sb3_mwm.common.layers import ViT

    vit = ViT(32, 1, 2)
    x = torch.randn(3, 17, 32)
    model = 2 * 3 * 17 * 32 * (96 + 32 + 2 * 128)  # the block's dense layers
    attention = 2 * 3 * 2 * (17 * 17 * 16 * 2)  # scores and output, per head
    counts = {}
    for amp in ("none", "bf16"):
        with torch.autocast("cpu", torch.bfloat16, enabled=amp == "bf16"):
            vit(x).float().sum().backward()  # the first bf16 call probes oneDNN once (96 FLOPs of its own)
            with FlopCounterMode(display=False) as forward:
                out = vit(x.requires_grad_(True))
            with FlopCounterMode(display=False) as backward:
                out.float().sum().backward()
        counts[amp] = forward.get_total_flops(), backward.get_total_flops()
    # Backward: two products per dense layer, four per attention (dv, dp, dq, dk; no recomputation).
    assert counts["none"] == counts["bf16"] == (model + attention, 2 * model + 2 * attention)


@pytest.mark.parametrize(("algo", "amp"), [("mwm", "none"), ("mwm", "bf16"), ("dreamerv2", "none")])
def test_throughput_product_breakdown_splits_each_update(throughput, algo, amp, capsys):
    """--products: every update's scope holds its own forward and backward products, FLOPs as counted."""
    import argparse
    from collections import defaultdict

    from torch.utils.flop_counter import FlopCounterMode

    args = argparse.Namespace(
        compile=False,
        compile_mode="default",
        preset="tiny",
        device="cpu",
        episodes=2,
        episode_length=40,
        no_tune_malloc=False,
    )
    model = throughput.build(algo, amp, args)
    model._train_iteration(defaultdict(float))
    breakdown = throughput.product_breakdown(model)
    parts = ["ae", "wm", "ac"] if algo == "mwm" else ["wm", "ac"]
    assert set(breakdown) == {*parts, "other"}
    for part in parts:
        r = breakdown[part]
        assert 0 < r["product_seconds"] < r["seconds"]
        assert r["other_seconds"] == pytest.approx(r["seconds"] - r["product_seconds"])
        kinds = [r[kind] for kind in ("forward", "backward_weight", "backward_other")]
        assert sum(kind["seconds"] for kind in kinds) == pytest.approx(r["product_seconds"])
        # The backward passes run inside their update's scope: weight gradients are attributed to it.
        assert all(kind["tflop"] > 0 and kind["gflops"] > 0 for kind in kinds), (part, r)
        # The rest by op kind: no product among them, at most the rest's time, the largest first.
        rest = r["rest_by_op"]
        assert rest and not set(rest) & (throughput.MATMUL_OPS | throughput.CONVOLUTION_OPS)
        assert sum(rest.values()) <= r["other_seconds"] + 1e-9 and list(rest.values()) == sorted(rest.values())[::-1]
    assert breakdown["other"]["product_seconds"] == 0  # replay sampling and transfers multiply nothing
    # The products' FLOPs (matrix products and convolutions, from the profiled shapes) are what
    # FlopCounterMode counts for the same iteration.
    with FlopCounterMode(display=False) as counter:
        model._train_iteration(defaultdict(float))
    counted = sum(breakdown[p][k]["tflop"] for p in breakdown for k in ("forward", "backward_weight", "backward_other"))
    assert counted == pytest.approx(counter.get_total_flops() / 1e12, rel=1e-3)
    throughput._print_products((algo, amp), breakdown)
    assert "bwd weight" in capsys.readouterr().out


def test_throughput_matmul_shapes_and_products_flag(throughput):
    shape = throughput._matmul_shape
    assert shape("aten::mm", [[4, 5], [5, 6]]) == (1, 4, 5, 6)
    assert shape("aten::addmm", [[6], [4, 5], [5, 6], [], []]) == (1, 4, 5, 6)
    assert shape("aten::bmm", [[3, 4, 5], [3, 5, 6]]) == (3, 4, 5, 6)
    assert shape("mkldnn::_linear_pointwise", [[2, 7, 5], [6, 5], [6], [], [], []]) == (1, 14, 5, 6)
    assert shape("mkldnn::_linear_pointwise", [[2, 7, 5], [2, 7, 6], [6, 5], [6], []]) == (1, 14, 5, 6)  # binary
    assert shape("aten::mkldnn_convolution", [[1, 3, 8, 8], [4, 3, 3, 3]]) is None
    flop = throughput._convolution_flop
    # 3 -> 4 channels, kernel 3, stride 2, padding 1 on 8x8: a 4x4 output, 27 multiply-adds per output value.
    assert flop("aten::convolution", [[2, 3, 8, 8], [4, 3, 3, 3]], [0, 0, 0, [2, 2], [1, 1], [1, 1], False]) == (
        2 * 2 * 4 * 16 * 27
    )
    # Transposed (weight in, out/groups, k, k): each of the 2x4x4x4 input values meets 3x3x3 outputs.
    assert flop("aten::convolution", [[2, 4, 4, 4], [4, 3, 3, 3]], [0, 0, 0, [2, 2], [0, 0], [1, 1], True]) == (
        2 * 2 * 4 * 16 * 27
    )
    backward = [[2, 4, 4, 4], [2, 3, 8, 8], [4, 3, 3, 3]]
    args = [0, 0, 0, 0, [2, 2], [1, 1], [1, 1], False, [0, 0], 1]
    assert flop("aten::convolution_backward", backward, [*args, [True, True, True]]) == 2 * (2 * 2 * 4 * 16 * 27)
    assert flop("aten::convolution_backward", backward, [*args, [False, True, True]]) == 2 * 2 * 4 * 16 * 27
    with pytest.raises(SystemExit):
        throughput.main(["--preset", "tiny", "--device", "cuda", "--products"])


def test_cpu_probes_measure_each_candidate_against_what_runs(monkeypatch, tmp_path):
    """The probes run at the tiny preset's shapes: the alternatives compute the same values as what
    runs, and each is timed and recorded with the machine."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks" / "probes"))
    import cpu_probes

    out = tmp_path / "probes.json"
    probes = ["gemm", "attention", "deconv", "decoder"]
    cpu_probes.main(["--preset", "tiny", "--probes", *probes, "--repeats", "1", "--rounds", "2", "--json", str(out)])
    report = json.loads(out.read_text())
    assert report["gemm_gflops"] and all(v > 0 for row in report["gemm_gflops"] for v in row["gflops"].values())
    assert len(report["attention"]) == 4 and all(row["max_abs_difference"] < 1e-4 for row in report["attention"])
    assert len(report["deconv"]) == 3 and all(row["max_abs_difference"] < 1e-4 for row in report["deconv"])
    decoder = report["decoder"]
    assert set(decoder["iteration_seconds_median"]) == {"subpixel", "transposed"}
    assert all(len(v) == 2 for v in decoder["iteration_seconds"].values())
    assert report["cpu_model"] and report["command"].startswith("python benchmarks/probes/cpu_probes.py")


@pytest.fixture
def gpu_check(monkeypatch):
    """``benchmarks/gpu_check.py`` as a module."""
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    import gpu_check

    return gpu_check


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on a machine without CUDA")
def test_gpu_check_refuses_a_machine_without_cuda(gpu_check, tmp_path, capsys):
    with pytest.raises(SystemExit):
        gpu_check.main(["--out", str(tmp_path)])
    assert "no CUDA device" in capsys.readouterr().err and not any(tmp_path.iterdir())


def test_gpu_check_runs_its_steps_on_the_cpu_and_records_them(gpu_check, tmp_path, capsys):
    # What a GPU machine runs in one call, here on the CPU: the short learn runs (the precision tests
    # and throughput.py have tests of their own), each in its own process, with carried wheels unpacked.
    wheels = tmp_path / "wheels"
    wheels.mkdir()
    with zipfile.ZipFile(wheels / "marker-1.0-py3-none-any.whl", "w") as archive:
        archive.writestr("gpu_check_marker.py", "")
    out = tmp_path / "out"
    args = ["--out", str(out), "--device", "cpu", "--learn-steps", "40", "--wheels", str(wheels), "--site"]
    # A budget no CPU overruns (each learn step gets 8 % of it): this checks the steps, not their speed.
    args += [str(tmp_path / "site"), "--budget-s", "7200"]
    assert gpu_check.main([*args, "--skip", "tests", "throughput", "compile"]) == 0
    record = json.loads((out / "gpu_check.json").read_text())
    learn = ["learn-none", "learn-bf16"] if native_bf16("cpu") else ["learn-none"]
    assert [step["name"] for step in record["steps"]] == learn
    for step in record["steps"]:
        assert step["status"] == "passed", step["output_tail"]
        assert "save -> load -> identical actions" in step["output_tail"] and "<LEARN_CHECK>" in step["command"]
    assert record["device"] == "cpu" and "torch" in record["versions"]
    assert (tmp_path / "site" / "gpu_check_marker.py").exists()
    assert f"{learn[-1]:<22} passed" in capsys.readouterr().out


def test_gpu_check_records_the_steps_its_budget_left_out(gpu_check, tmp_path):
    out = tmp_path / "out"
    assert gpu_check.main(["--out", str(out), "--device", "cpu", "--budget-s", "0", "--skip", "tests"]) == 1
    steps = json.loads((out / "gpu_check.json").read_text())["steps"]
    learn = ["learn-none", "learn-bf16"] if native_bf16("cpu") else ["learn-none"]
    assert [step["name"] for step in steps] == ["throughput", *learn, "compile"]
    assert all(step["status"] == "not run: the budget was spent" for step in steps)


def test_gpu_check_step_past_its_time_is_killed_with_its_helpers(gpu_check, tmp_path):
    marker = tmp_path / "helper_alive"
    helper = f"import time; time.sleep(2); open({str(marker)!r}, 'w').close()"
    code = (
        f"import subprocess, sys, time; subprocess.Popen([sys.executable, '-c', {helper!r}]); print('up', flush=True)"
    )
    code += "; time.sleep(30)"
    result = gpu_check._step("slow", [sys.executable, "-c", code], 1.0, dict(os.environ))
    assert result["status"] == "timed out after 1 s" and "up" in result["output_tail"] and result["seconds"] < 10
    time.sleep(3)
    assert not marker.exists()  # the helper went with the step


def _protocol_spec(tmp_path, algo: str, seed: int) -> RunSpec:
    return _tiny_reach_spec(tmp_path, seed, algo=algo, eval_episodes=2, overrides={"pretrain_updates": 2})


def test_runs_have_their_own_goal_sequences_and_methods_are_evaluated_on_paired_episodes(tmp_path, monkeypatch):
    import numpy as np

    from sb3_mwm.benchmarking import eval_episode_seeds, resume_env_seed, train_env_seed
    from sb3_mwm.common.config import MWMConfig
    from sb3_mwm.envs.metaworld import MetaWorldEnv

    resets: list[tuple[object, bytes]] = []  # (seed passed to reset, first frame) of every reset, in order
    reset = MetaWorldEnv.reset

    def recording_reset(self, *, seed=None, options=None):
        obs, info = reset(self, seed=seed, options=options)
        resets.append((seed, obs.tobytes()))
        return obs, info

    monkeypatch.setattr(MetaWorldEnv, "reset", recording_reset)
    logs, results = {}, {}
    for algo, seed in (("mwm", 0), ("dreamerv2", 0), ("mwm", 1)):
        resets.clear()
        spec = _protocol_spec(tmp_path, algo, seed)
        if seed == 1:  # stopped after its first point and resumed: the same protocol, a segment each
            first = run_one(spec, max_points=1)
            assert len(first["segments"]) == 1 and first["segments"][0]["policy_steps"] == 0
        results[algo, seed] = run_one(spec)
        logs[algo, seed] = list(resets)
    resumed = results["mwm", 1]
    assert [segment["policy_steps"] for segment in resumed["segments"]] == [0, 150]
    # Training after the first evaluation went on from the run's own seed: the post-evaluation seed, or in
    # the resumed run (stopped right after that evaluation) the resumed segment's seed.
    after = {key: result["train_env_seeds"][0] for key, result in results.items()}
    after["mwm", 1] = resume_env_seed(1, 150)
    assert resumed["segments"][1]["env_seed"] == after["mwm", 1]
    for key, result in results.items():
        seeds = [eval_episode_seeds(key[1], i, 2) for i in range(2)]
        assert result["evaluation"]["episode_seeds"] == seeds and result["evaluation"]["protocol"] == "authors"
        assert result["train_env_seeds"] == [train_env_seed(key[1], i) for i in range(2)]
        # Every evaluation episode was reset with its seed, and training went on from the run's own seed.
        seeded = [s for s, _ in logs[key] if s is not None]
        assert seeds[0][0] in seeded and seeds[1][1] in seeded and after[key] in seeded
    # Paired: both methods met the same evaluation episodes (same seeds, same first frames) at the same point.
    frames = {key: {s: f for s, f in log if s is not None} for key, log in logs.items()}
    for s in eval_episode_seeds(0, 0, 2) + eval_episode_seeds(0, 1, 2):
        assert frames["mwm", 0][s] == frames["dreamerv2", 0][s]
    # Two seeds share no evaluation episode, and after an evaluation their training goal sequences differ.
    assert not set(sum(results["mwm", 0]["evaluation"]["episode_seeds"], [])) & set(
        sum(results["mwm", 1]["evaluation"]["episode_seeds"], [])
    )

    def after_first_eval(key):  # first frames of the training episodes that follow the first evaluation
        log = logs[key]
        start = [s for s, _ in log].index(after[key])
        return [f for _, f in log[start : start + 3]]

    assert results["mwm", 0]["train_env_seeds"][0] != results["mwm", 1]["train_env_seeds"][0]
    assert after["mwm", 0] != after["mwm", 1]
    assert after_first_eval(("mwm", 0))[0] != after_first_eval(("mwm", 1))[0]
    # The record names every resolved config field, the code and machine of each segment.
    record = results["dreamerv2", 0]
    assert set(record["config"]) == {f.name for f in dataclasses.fields(MWMConfig)}
    assert record["config"]["pretrain_updates"] == 2 and record["config"]["reward_dist"] == "gaussian"
    assert record["config"]["batch_size"] == 4 and np.isclose(record["config"]["actor_lr"], 3e-4)
    assert len(record["segments"]) == 1 and {"git_commit", "git_dirty", "cpu_model", "amp", "policy_steps"} <= set(
        record["segments"][0]
    )
    assert "git_dirty" in record


def _records(values: dict[tuple[str, str, int], list[float]], steps=(10_000, 30_000, 50_000)) -> list[dict]:
    return [
        {"method": m, "task": t, "seed": s, "steps": list(steps), "success_rates": list(v)}
        for (m, t, s), v in values.items()
    ]


def test_aggregate_gives_rliables_estimators_with_stratified_bootstrap_cis():
    import numpy as np

    from sb3_mwm.benchmarking import (
        aggregate,
        aggregate_statement,
        iqm,
        probability_of_improvement,
        stratified_resamples,
    )

    rng = np.random.default_rng(0)
    x, y = rng.random((5, 4)), rng.random((5, 4))
    # rliable's estimators, written out: scipy's 25 % trimmed mean and the per-task Mann-Whitney U / (n m).
    from scipy.stats import mannwhitneyu, trim_mean

    assert np.isclose(iqm(x), trim_mean(x.reshape(-1), 0.25))
    u = [mannwhitneyu(x[:, t], y[:, t]).statistic / 25 for t in range(4)]
    assert np.isclose(probability_of_improvement(x, y), np.mean(u))
    # Stratified: every resampled run of task t is one of task t's runs.
    resampled = stratified_resamples(x, 200, rng)
    assert resampled.shape == (200, 5, 4) and all(np.isin(resampled[:, :, t], x[:, t]).all() for t in range(4))
    # A method ahead on every (task, seed) run: P(improvement) 1 with a CI of [1, 1]; equal runs: 0.5.
    values = {}
    for t in ("a", "b", "c"):
        for s in (0, 1, 2):
            values["mwm", t, s] = [0.1 * s, 0.8, 0.9]
            values["dreamerv2", t, s] = [0.1 * s, 0.1, 0.2]
    values["dreamerv2", "d", 0] = [1.0, 1.0, 1.0]  # a task only one method ran is left out
    out = aggregate(_records(values), reps=2000)
    assert out["tasks"] == ["a", "b", "c"]
    assert out["steps"] == [10_000, 30_000, 50_000] and out["runs_per_task"] == 3
    assert out["improvement"]["mwm > dreamerv2"]["value"] == [0.5, 1.0, 1.0]
    assert out["improvement"]["mwm > dreamerv2"]["ci"][1] == [1.0, 1.0]
    assert np.isclose(out["methods"]["mwm"]["iqm"][1], 0.8) and out["methods"]["mwm"]["iqm_ci"][1] == [0.8, 0.8]
    low, high = out["methods"]["mwm"]["mean_ci"][0]
    assert low < out["methods"]["mwm"]["mean"][0] < high  # seeds differ at 10K: a CI of some width
    # The sentence the README states, at the last step: "ahead" only where P(improvement)'s CI excludes 0.5.
    assert aggregate_statement(out) == (
        "At 50K env steps over 3 task(s) × 3 seed(s): MWM IQM 0.90 [0.90, 0.90] vs DreamerV2 0.20 [0.20, 0.20], "
        "P(MWM > DreamerV2) = 1.00 [1.00, 1.00]: MWM ahead (its CI excludes 0.5); over all 9 paired runs, "
        "MWM - DreamerV2 = +0.70, exact sign-flip permutation test p = 0.00."
    )
    assert out["paired"]["mwm - dreamerv2"]["p"] == 2 / 2**9  # only the observed signs and their mirror
    assert aggregate_statement(out, first="dreamerv2", second="mwm").endswith(
        "= 0.00 [0.00, 0.00]: MWM ahead (its CI excludes 0.5); over all 9 paired runs, DreamerV2 - MWM = -0.70, "
        "exact sign-flip permutation test p = 0.00."
    )
    tied = aggregate(
        _records({(m, t, s): [0.1 * s, 0.5, 0.2 * s] for m in ("mwm", "dreamerv2") for t in "ab" for s in range(3)}),
        reps=500,
    )
    assert tied["improvement"]["mwm > dreamerv2"]["value"][-1] == 0.5
    assert aggregate_statement(tied).endswith(
        ": not separated (its CI includes 0.5); over all 6 paired runs, MWM - DreamerV2 = +0.00, "
        "exact sign-flip permutation test p = 1.00."
    )
    assert aggregate_statement(aggregate(_records({("mwm", "a", 0): [0.5, 0.5, 0.5]}), reps=10)) == ""
    # One run per task: its bootstrap "CI" is the point itself, so nothing is called ahead however far apart.
    single = aggregate(
        _records({("mwm", t, 0): [0.0, 0.0, 0.9] for t in "ab"} | {("dreamerv2", t, 0): [0.0] * 3 for t in "ab"}),
        reps=200,
    )
    assert single["runs_per_task"] == 1 and single["improvement"]["mwm > dreamerv2"]["ci"][-1] == [1.0, 1.0]
    assert ": not called (1 run(s) per task: too few for its CI); over all 2 paired runs" in aggregate_statement(single)
    # Two runs per task: a CI that excludes 0.5 is still too narrow to call a method ahead.
    two = aggregate(
        _records(
            {("mwm", t, s): [0.0, 0.2 * s, 0.9] for t in "ab" for s in (0, 1)}
            | {("dreamerv2", t, s): [0.0, 0.0, 0.1 * s] for t in "ab" for s in (0, 1)}
        ),
        reps=200,
    )
    assert two["improvement"]["mwm > dreamerv2"]["ci"][-1][0] > 0.5
    assert ": not called (2 run(s) per task: too few for its CI)" in aggregate_statement(two)


def test_paired_permutation_test_is_exact_and_takes_every_pair():
    import numpy as np

    from sb3_mwm.benchmarking import paired_permutation_test, paired_scores

    assert paired_permutation_test([1, 1, 1], [0, 0, 0]) == 2 / 8  # all + or all -: 2 of the 8 sign patterns
    assert paired_permutation_test([1, 0], [0, 1]) == 1.0
    assert paired_permutation_test([0.5, 0.2], [0.5, 0.2]) == 1.0  # no difference at all
    # Beyond the exact limit, random sign patterns estimate the same p-value.
    rng = np.random.default_rng(1)
    x, y = rng.random(12), rng.random(12)
    exact = paired_permutation_test(x, y)
    assert abs(paired_permutation_test(x, y, exact_up_to=5, draws=50_000) - exact) < 0.01
    # Pairs are (task, seed) both methods reached the step, however many seeds each task has.
    scores = {("mwm", "a", 0): [0.1], ("mwm", "a", 1): [0.2], ("mwm", "b", 0): [0.3]}
    scores |= {("dreamerv2", "a", 1): [0.0], ("dreamerv2", "b", 0): [0.1], ("dreamerv2", "c", 0): [0.9]}
    first, second = paired_scores(_records(scores, steps=(10_000,)), 10_000, "mwm", "dreamerv2")
    assert first.tolist() == [0.2, 0.3] and second.tolist() == [0.0, 0.1]


def test_aggregate_pairs_the_seeds_and_steps_every_method_has(tmp_path):
    import json

    from sb3_mwm.benchmarking import score_matrices, write_aggregate

    values = {("mwm", "metaworld_reach", s): [0.0, 0.5, 1.0] for s in (0, 1, 2)}
    values.update({("dreamerv2", "metaworld_reach", s): [0.0, 0.2, 0.4] for s in (0, 2)})
    records = _records(values)
    records[0] = {**records[0], "steps": [10_000, 30_000], "success_rates": [0.0, 0.5]}  # mwm seed 0 still running
    tasks, matrices = score_matrices(records)
    assert tasks == ["metaworld_reach"] and sorted(matrices) == [10_000, 30_000]
    assert matrices[30_000]["mwm"].tolist() == [[0.5], [0.5]] and matrices[30_000]["dreamerv2"].tolist() == [
        [0.2],
        [0.2],
    ]
    markdown = write_aggregate(records, tmp_path, reps=500)
    assert "| 30K | ours |" in markdown and "| 30K | paper |" in markdown and "P(mwm > dreamerv2)" in markdown
    saved = json.loads((tmp_path / "aggregate.json").read_text())
    assert saved["ours"]["runs_per_task"] == 2 and saved["paper"]["runs_per_task"] == 5
    assert markdown.splitlines()[-1] == saved["statement"] and saved["statement"].startswith(
        "At 30K env steps over 1 task"
    )
    assert "The paper on the same tasks (5 seeds): MWM IQM" in saved["statement"]
    assert (tmp_path / "aggregate.png").stat().st_size > 5_000
    assert "; runs so far (none finished" in markdown  # no run is marked finished: every run, at shared points
    # Once every method has a finished run on a shared (task, seed), a run in progress on another task no
    # longer cuts the curves back to its first point: the aggregate is over the finished runs.
    done = [{**r, "finished": True} for r in records[1:]]
    started = _records({(m, "metaworld_window_open", 0): [0.0] for m in ("mwm", "dreamerv2")}, steps=(10_000,))
    markdown = write_aggregate(done + started, tmp_path, reps=200)
    saved = json.loads((tmp_path / "aggregate.json").read_text())
    assert saved["ours"]["tasks"] == ["metaworld_reach"] and saved["ours"]["steps"] == [10_000, 30_000, 50_000]
    assert saved["ours"]["selection"] == "finished runs (2 in progress left out)" and "; finished runs (2" in markdown
    assert saved["statement"].startswith("At 50K env steps over 1 task(s) × 1 seed(s)")


def test_timed_checkpoints_between_points_and_a_resume_from_one(tmp_path, monkeypatch):
    import sb3_mwm.benchmarking.runner as benchmarking

    spec = _tiny_reach_spec(tmp_path, seed=3, checkpoint_minutes=1e-9, chunk_steps=25)
    taken, kill_at = [], [200]
    checkpoint = benchmarking._checkpoint

    def record(model, folder):
        if model.num_timesteps >= kill_at[0]:  # killed between the two points, before this checkpoint
            raise KeyboardInterrupt
        taken.append(model.num_timesteps)
        checkpoint(model, folder)

    monkeypatch.setattr(benchmarking, "_checkpoint", record)
    with pytest.raises(KeyboardInterrupt):
        run_one(spec)
    assert taken == [25, 50, 75, 100, 125, 150, 175]  # after every 25-step piece, and at the 300-env-step point
    progress = json.loads((spec.folder / "progress.json").read_text())
    assert progress["policy_steps"] == 175 and benchmarking.read_result(spec)["steps"] == [300]
    # Resumed from the checkpoint between the points, and killed again before the next point.
    kill_at[0] = 225
    with pytest.raises(KeyboardInterrupt):
        run_one(spec)
    assert taken[-1] == 200
    monkeypatch.setattr(benchmarking, "_checkpoint", checkpoint)
    final = run_one(spec)
    assert final["finished"] and final["steps"] == [300, 500]
    # Every segment that trained is in the record, the one killed before reaching a point too.
    assert [s["policy_steps"] for s in final["segments"]] == [0, 175, 200]
    assert final["segments"][1]["env_seed"] == benchmarking.resume_env_seed(3, 175)
    assert final["segments"][2]["env_seed"] == benchmarking.resume_env_seed(3, 200)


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


class _Killed(Exception):
    """A machine shut down at some moment of a checkpoint."""


class _TaggedModel:
    """Writes a replay folder and a model zip that both name the model's step, as the real ones pair."""

    def __init__(self, tag: str, kill_in: str | None = None):
        self.tag, self.kill_in = tag, kill_in

    def save_replay_buffer(self, path):
        os.makedirs(path)
        if self.kill_in == "replay":
            raise _Killed  # a folder with some arrays and no meta.json yet
        with open(os.path.join(path, "meta.json"), "w") as handle:
            handle.write(self.tag)

    def save(self, path):
        if self.kill_in == "model":
            with open(path, "wb") as handle:
                handle.write(b"PK\x03\x04 half a zip")
            raise _Killed
        with zipfile.ZipFile(path, "w") as archive:
            archive.writestr("tag", self.tag)


def _pair(folder) -> tuple[str | None, str | None]:
    replay = folder / "replay" / "meta.json"
    model = folder / "checkpoint.zip"
    return (
        replay.read_text() if replay.exists() else None,
        zipfile.ZipFile(model).read("tag").decode() if model.exists() else None,
    )


@pytest.mark.parametrize(
    ("first", "kill", "expected"),
    [  # killed while writing the replay or the model, at each rename, while removing the old replay
        (True, "replay", None), (True, "model", None), (True, "rename 0", None), (True, "rename 1", "new"),
        (True, "rmtree", "new"), (False, "replay", "old"), (False, "model", "old"), (False, "rename 0", "old"),
        (False, "rename 1", "old"), (False, "rename 2", "new"), (False, "rmtree", "new"),
    ],
)  # fmt: skip
def test_a_checkpoint_killed_at_any_moment_leaves_a_consistent_pair(tmp_path, monkeypatch, first, kill, expected):
    import sb3_mwm.benchmarking.runner as benchmarking

    if not first:
        benchmarking._checkpoint(_TaggedModel("old"), tmp_path)
    renames, real_replace, real_rmtree = [0], os.replace, shutil.rmtree

    def replace(source, target):
        if kill == f"rename {renames[0]}":
            raise _Killed
        renames[0] += 1
        real_replace(source, target)

    def rmtree(path, ignore_errors=False):
        # The old replay's removal after the swap (a first checkpoint makes two renames, a later one three).
        if kill == "rmtree" and str(path).endswith("replay.old") and renames[0] == (2 if first else 3):
            raise _Killed
        real_rmtree(path, ignore_errors=ignore_errors)

    monkeypatch.setattr(benchmarking.os, "replace", replace)
    monkeypatch.setattr(benchmarking.shutil, "rmtree", rmtree)
    model = _TaggedModel("new", kill_in=kill if kill in ("replay", "model") else None)
    with pytest.raises(_Killed):
        benchmarking._checkpoint(model, tmp_path)
    monkeypatch.undo()
    benchmarking._recover_checkpoint(tmp_path)
    replay, saved = _pair(tmp_path)
    assert replay == saved == expected  # the old pair, the new one, or (a first checkpoint killed early) none
    assert sorted(p.name for p in tmp_path.iterdir()) == ([] if saved is None else ["checkpoint.zip", "replay"])
    benchmarking._checkpoint(_TaggedModel("next"), tmp_path)  # and the next checkpoint goes through
    assert _pair(tmp_path) == ("next", "next")


def test_a_run_with_a_checkpoint_and_no_replay_stops_instead_of_starting_over(tmp_path):
    spec = _tiny_reach_spec(tmp_path, seed=3)
    spec.folder.mkdir(parents=True)
    (spec.folder / "result.json").write_text(json.dumps({"steps": [300], "finished": False}))
    (spec.folder / "checkpoint.zip").write_bytes(b"")
    with pytest.raises(RuntimeError, match="a checkpoint but no replay"):
        run_one(spec)
    assert json.loads((spec.folder / "result.json").read_text())["steps"] == [300]  # the record untouched


def test_subsample_power_counts_the_draws_that_resolve_the_gap():
    from sb3_mwm.benchmarking import subsample_power

    def reference(mwm, dreamerv2):
        return [
            {"task": task, "method": method, "seed": seed, "steps": [50_000], "success_rates": [rates[seed]]}
            for task in ("metaworld_a", "metaworld_b")
            for method, rates in (("mwm", mwm), ("dreamerv2", dreamerv2))
            for seed in range(5)
        ]

    apart = subsample_power(reference([1.0] * 5, [0.0] * 5), ["metaworld_a", "metaworld_b"], 50_000, 3, 20, 500)
    assert apart["ahead"] == 1.0 and apart["behind"] == 0.0 and apart["reference_value"] == 1.0
    same = [0.0, 0.2, 0.5, 0.8, 1.0]
    tied = subsample_power(reference(same, same), ["metaworld_a", "metaworld_b"], 50_000, 3, 20, 500)
    assert tied["ahead"] < 0.5 and tied["reference_value"] == 0.5
    # The other way round is "behind", never "ahead".
    flipped = subsample_power(reference([0.0] * 5, [1.0] * 5), ["metaworld_a", "metaworld_b"], 50_000, 3, 20, 500)
    assert flipped["ahead"] == 0.0 and flipped["behind"] == 1.0
    with pytest.raises(ValueError, match="more than the reference's 5 runs"):
        subsample_power(reference(same, same), ["metaworld_a"], 50_000, 6)
    with pytest.raises(ValueError, match="no mwm and dreamerv2 runs"):
        subsample_power(reference(same, same), ["metaworld_a"], 30_000, 3)


def test_power_script_on_the_papers_curves(tmp_path):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import power

    results = power.main(["--steps", "50000", "--draws", "10", "--reps", "300", "--json", str(tmp_path / "p.json")])
    assert results[0]["tasks"] == sorted(f"metaworld_{t.replace('-', '_')}" for t in power.FAIR_TASKS)
    assert results[0]["reference_value"] > 0.8  # the paper: 0.84 at 50K on these four tasks
    record = json.loads((tmp_path / "p.json").read_text())
    assert record["command"].startswith("python benchmarks/power.py --steps 50000") and record["results"] == results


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
