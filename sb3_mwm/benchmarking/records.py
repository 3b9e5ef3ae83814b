"""Provenance and records: versions, hardware and commit stored with every result; result files and training logs."""

from __future__ import annotations

import csv
import importlib.metadata
import json
import os
import pathlib
import shutil
import subprocess
import sys
import time

from sb3_mwm.benchmarking.specs import RunSpec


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


RESULTS_FOLDER = "benchmarks/results/"
"""Where the benchmarks' results live: files there, tracked or not, do not make a checkout dirty."""


def git_state() -> tuple[str | None, bool | None]:
    """(commit, whether tracked files outside :data:`RESULTS_FOLDER` have uncommitted changes or the package or
    ``benchmarks/`` has untracked files outside it) of the checkout this package runs from;
    ``(None, None)`` outside a git checkout (an installed wheel)."""
    here = pathlib.Path(__file__).parent
    # Untracked (not ignored) files in the package or the benchmark scripts change what runs as much as edits do.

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
    untracked = git("ls-files", "--others", "--exclude-standard", "--full-name", "--", ":/sb3_mwm", ":/benchmarks")
    if status is None or untracked is None:
        return commit, None
    # Paths from the repository's root; results (records, tables, plots) change nothing that runs.
    changed = [line[3:].split(" -> ")[-1] for line in status.splitlines() if line.strip()]
    changed += [line for line in untracked.splitlines() if line.strip()]
    return commit, any(not path.startswith(RESULTS_FOLDER) for path in changed)


def command_line(script: str, argv: list[str] | None) -> str:
    """The command that ran ``script`` (``argv`` as given to its ``main``, else ``sys.argv``), for its results."""

    return " ".join(["python", script, *(sys.argv[1:] if argv is None else argv)])


def provenance(script: str, argv: list[str] | None, device: str = "cpu", preset: str | None = None, amp=None) -> dict:
    """What every benchmark record starts with: the command that ran ``script`` and
    :func:`environment_record` (take it before a script rewrites tracked outputs, so the dirty flag is the
    checkout's as the script started)."""
    return {"command": command_line(script, argv), **environment_record(device, preset, amp)}


def write_record(path: str | os.PathLike, record: dict) -> pathlib.Path:
    """Write a benchmark record as indented JSON (atomically, as the runner's results), its folder made
    first; returns the path."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_json(path, record)
    return path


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


def _segment_record(model) -> dict:
    """Where and on what code one (resumed) segment of a run ran: a part of :func:`environment_record`."""
    record = environment_record(str(model.device), None, model.policy.amp)
    return {
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "policy_steps": int(model.num_timesteps),
        **{key: record[key] for key in ("git_commit", "git_dirty", "device_name", "cpu_model", "torch_threads", "amp")},
        "torch": record["versions"]["torch"],
    }
