"""The resumable runner: stops, resumes and checkpoints that survive being killed."""

import dataclasses
import json
import os
import pathlib
import shutil
import signal
import subprocess
import time
import zipfile

import pytest

from sb3_mwm.benchmarking import run_one
from tests.benchmark_helpers import run_smoke, tiny_reach_spec


def test_killed_run_resumes_from_its_checkpoint(tmp_path):
    run = tmp_path / "runs" / "mwm_metaworld_reach_seed0"
    process = run_smoke(tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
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
    resumed = run_smoke(tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    output, _ = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, output
    final = json.loads((run / "result.json").read_text())
    assert final["finished"] and final["steps"] == [300, 500, 700, 900]
    n = len(partial["steps"])
    assert final["success_rates"][:n] == partial["success_rates"] and final["steps"][:n] == partial["steps"]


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


def test_run_in_progress_resumed_with_a_larger_budget_records_it(tmp_path):
    spec = tiny_reach_spec(tmp_path, seed=2)
    first = run_one(spec, max_points=1)
    assert first["steps"] == [300] and first["budget"] == 500
    final = run_one(dataclasses.replace(spec, budget=700))  # the queue restarted to run longer
    assert final["steps"] == [300, 500, 700] and final["finished"]
    assert final["budget"] == 700 and final["budgets"] == [500, 700]
    assert final["segments"][-1]["budget"] == 700 and final["segments"][-1]["buffer_size"] == 350 + 1000
    assert final["segments"][-1]["torch_threads"] >= 1
    assert _open_files_under(spec.folder) == []  # each segment's progress.csv closed with its run


@pytest.mark.parametrize("keep_replay", [False, True])
def test_run_one_stops_and_continues(tmp_path, keep_replay):
    spec = tiny_reach_spec(tmp_path, seed=1, keep_replay=keep_replay)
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


def test_timed_checkpoints_between_points_and_a_resume_from_one(tmp_path, monkeypatch):
    import sb3_mwm.benchmarking.runner as benchmarking

    spec = tiny_reach_spec(tmp_path, seed=3, checkpoint_minutes=1e-9, chunk_steps=25)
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
    spec = tiny_reach_spec(tmp_path, seed=3)
    spec.folder.mkdir(parents=True)
    (spec.folder / "result.json").write_text(json.dumps({"steps": [300], "finished": False}))
    (spec.folder / "checkpoint.zip").write_bytes(b"")
    with pytest.raises(RuntimeError, match="a checkpoint but no replay"):
        run_one(spec)
    assert json.loads((spec.folder / "result.json").read_text())["steps"] == [300]  # the record untouched
