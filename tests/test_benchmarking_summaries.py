"""Summaries and plots: a smoke run end to end, the points tables, curves and results pages, diagnose."""

import json
import math
import shutil
import subprocess

import pytest

from sb3_mwm.benchmarking import load_reference, run_one
from tests.benchmark_helpers import ROOT, SMOKE, run_smoke, tiny_reach_spec


def test_smoke_run_writes_results_summary_and_plot(tmp_path):
    process = run_smoke(tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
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
    again = run_smoke(tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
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


def test_a_run_in_progress_does_not_cut_its_methods_curve_back():
    from sb3_mwm.benchmarking.plots import method_curve

    finished = ([10_000, 30_000, 50_000], [0.0, 0.4, 0.8])
    running = ([10_000], [0.2])
    curve = method_curve([finished, running])
    assert curve["steps"].tolist() == [10_000, 30_000, 50_000]  # every point the finished run reached
    assert curve["runs"].tolist() == [2, 1, 1]
    assert curve["mean"].tolist() == pytest.approx([0.1, 0.4, 0.8])
    assert curve["low"].tolist() == [0.0, 0.4, 0.8] and curve["high"].tolist() == [0.2, 0.4, 0.8]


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


def test_diagnose_reads_each_model_on_each_runs_episodes(tmp_path, monkeypatch):
    # benchmarks/diagnose.py on two finished tiny runs that kept their replays: 2 models x 2 runs' episodes.
    monkeypatch.syspath_prepend(str(ROOT / "benchmarks"))
    import diagnose

    specs = [
        tiny_reach_spec(tmp_path, seed=0, algo=algo, budget=300, keep_replay=True) for algo in ("mwm", "dreamerv2")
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
