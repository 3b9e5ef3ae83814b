"""benchmarks/gpu_check.py on a machine without CUDA and with its steps run on the CPU."""

import json
import os
import sys
import time
import zipfile

import pytest
import torch

from sb3_mwm.common.precision import native_bf16
from tests.benchmark_helpers import ROOT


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
