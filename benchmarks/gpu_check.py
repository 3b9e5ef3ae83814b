"""One-call check of the CUDA paths on a GPU machine: correctness, a short training run, throughput.

    python benchmarks/gpu_check.py --out OUT_DIR [--device cuda] [--iterations 3] [--budget-s 540]

Meant for a GPU machine lent for a few minutes, on a machine with PyTorch but no package
registry. What it lacks travels as pure-Python wheels in ``.gpu_wheels/`` (git-ignored), fetched
beforehand where a registry is reachable::

    pip download --no-deps -d .gpu_wheels stable-baselines3==2.9.2 gymnasium==1.4.0 farama-notifications==0.0.6

and unpacked onto ``PYTHONPATH`` with the repository (nothing is installed). Then one command, with
``.gpu_wheels`` carried: ``MUJOCO_GL=egl python benchmarks/gpu_check.py --out $OUT``. Each step runs in
its own process, with the smaller of its cap and what is left of ``--budget-s``, so that a failure
or an overrun still leaves the other steps' results:

1. ``benchmarks/throughput.py`` at paper size, eager fp32 / bf16 / fp16 in one process (the JSON a
   short GPU loan is for, so it goes first);
2. the precision tests (``tests/test_precision.py``) on the device (``SB3_MWM_TEST_DEVICE``): bf16 /
   fp16 autocast and ``torch.compile`` compute eager fp32's losses within their precision;
3. a short tiny-preset ``learn`` of MWM and DreamerV2 on the pixel point mass per precision (fp32,
   bf16, fp16 with its GradScalers, and bf16 with CUDA-graph compilation), the replay on the device,
   then save -> load -> identical deterministic actions;
4. ``throughput.py`` again, bf16 under ``torch.compile`` (``reduce-overhead``: CUDA graphs).

Writes ``gpu_check.json`` (each step's status, seconds and output tail, and the environment;
rewritten after every step) and the throughput JSONs into ``--out``, prints a summary, and exits
non-zero if a step did not pass. ``--device cpu`` runs the same steps on the CPU (fp16 and the
CUDA-graph run left out, and bf16 too where the CPU has no native bf16).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import signal
import subprocess
import sys
import tempfile
import time
import zipfile

ROOT = pathlib.Path(__file__).resolve().parent.parent
NO_CUDA = "--device {device}: this machine has no CUDA device torch can use (torch.cuda.is_available() is False)"

LEARN_CHECK = """
import os, sys, tempfile, time, torch
from sb3_mwm import MWM, DreamerV2
from tests.helpers import deterministic_actions
from tests.pointmass import PixelPointMass
device, amp, compile_mode, steps = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
options = dict(compile=True, compile_mode=compile_mode) if compile_mode != "none" else {}
storage = "device" if device.startswith("cuda") else "memory"

for algorithm in (MWM, DreamerV2):
    # The preset's 100 AE-initialisation / pretraining updates at the default 600 steps, steps / 6 below it.
    start_updates = {"ae_init_updates" if algorithm is MWM else "pretrain_updates": max(1, min(100, steps // 6))}
    model = algorithm(PixelPointMass(), preset="tiny", seed=0, device=device, amp=amp, replay_storage=storage,
                      learning_starts=steps // 2, **start_updates, **options)
    start = time.perf_counter()
    model.learn(steps)
    seconds = time.perf_counter() - start
    assert model.device.type == torch.device(device).type, model.device
    assert model.n_model_updates > 0
    with tempfile.TemporaryDirectory() as folder:  # a folder of its own: concurrent checks never share a file
        path = os.path.join(folder, "model.zip")
        model.save(path)
        loaded = algorithm.load(path, device=device)
    assert deterministic_actions(loaded) == deterministic_actions(model), "save -> load changed the actions"
    print(f"{algorithm.__name__} amp={amp} compile={compile_mode}: learn({steps}) {seconds:.1f} s on {model.device}"
          f" ({model.n_model_updates} updates), save -> load -> identical actions")
"""


def _step(name: str, command: list[str], timeout: float, env: dict[str, str]) -> dict:
    """Run one step in its own process; its status, seconds and output tail."""
    shown = ["<LEARN_CHECK>" if part == LEARN_CHECK else part for part in command]
    print(f"== {name}: {' '.join(shown)}", flush=True)
    start = time.perf_counter()
    # A process group of its own, so that an overrun kills the step's helpers too (compile workers hold GPUs).
    with subprocess.Popen(
        command, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
    ) as process:
        try:
            output, _ = process.communicate(timeout=timeout)
            status = "passed" if process.returncode == 0 else f"failed (exit {process.returncode})"
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            output, _ = process.communicate()
            status = f"timed out after {timeout:.0f} s"
    seconds = time.perf_counter() - start
    print(output[-3000:], flush=True)
    print(f"== {name}: {status} in {seconds:.0f} s", flush=True)
    return {"name": name, "command": shown, "status": status, "seconds": seconds, "output_tail": output[-6000:]}


def _environment(wheels: pathlib.Path, target: pathlib.Path) -> dict[str, str]:
    """The steps' environment: the repository and any carried wheels on the path, unpacked once."""
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    paths = [str(ROOT)]
    found = sorted(wheels.glob("*.whl")) if wheels.is_dir() else []
    if found:
        target.mkdir(parents=True, exist_ok=True)
        for wheel in found:  # pure-Python wheels: unpacking is installing
            with zipfile.ZipFile(wheel) as archive:
                archive.extractall(target)
        paths.insert(0, str(target))
    env["PYTHONPATH"] = os.pathsep.join(paths + [env["PYTHONPATH"]] if env.get("PYTHONPATH") else paths)
    return env


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="folder for gpu_check.json and the throughput JSONs")
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--preset", default="metaworld", help="throughput's preset (the paper's sizes by default)")
    parser.add_argument("--iterations", type=int, default=3, help="throughput rounds")
    parser.add_argument("--learn-steps", type=int, default=600, help="policy steps of each short learn run")
    parser.add_argument("--wheels", default=str(ROOT / ".gpu_wheels"), help="folder of carried wheels")
    parser.add_argument(
        "--site",
        default=str(pathlib.Path(tempfile.gettempdir()) / "gpu_check_site"),
        help="where the wheels are unpacked",
    )
    parser.add_argument("--budget-s", type=float, default=540, help="time for all steps; each gets its share")
    parser.add_argument("--skip", nargs="*", default=[], choices=["tests", "learn", "throughput", "compile"])
    args = parser.parse_args(argv)

    import torch

    cuda = args.device.startswith("cuda")
    if cuda and not torch.cuda.is_available():
        parser.error(NO_CUDA.format(device=args.device))
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = _environment(pathlib.Path(args.wheels), pathlib.Path(args.site))
    env["SB3_MWM_TEST_DEVICE"] = args.device
    sys.path[:0] = env["PYTHONPATH"].split(os.pathsep)  # this process too imports the package (and its wheels)
    from sb3_mwm.benchmarking import provenance, write_record
    from sb3_mwm.common.precision import native_bf16

    python = sys.executable
    throughput = [python, "benchmarks/throughput.py", "--algos", "mwm", "dreamerv2", "--preset", args.preset]
    throughput += ["--iterations", str(args.iterations), "--device", args.device]
    # bf16 only where the device runs it natively (an AVX2-only CPU emulates it ~40x slower).
    amps = ["none", "bf16", "fp16"] if cuda else ["none", "bf16"] if native_bf16("cpu") else ["none"]
    # (name, command, cap as a share of the budget). The eager throughput, the result a short GPU loan is
    # for, runs first; the compiled one, whose compilation may take longest, last. Each step gets
    # the smaller of its cap and what is left, and the record is rewritten after every step, so a
    # command killed from outside still leaves what was done.
    learn = [(amp, "none", 0.08) for amp in amps] + ([("bf16", "reduce-overhead", 0.15)] if cuda else [])
    steps = [
        ("throughput", throughput + ["--amp", *amps, "--json", str(out / "throughput_eager.json")], 0.5),
        ("tests", [python, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/test_precision.py"], 0.2),
        *(
            (
                f"learn-{amp}" + ("-compiled" if mode != "none" else ""),
                [python, "-c", LEARN_CHECK, args.device, amp, mode, str(args.learn_steps)],
                cap,
            )
            for amp, mode, cap in learn
        ),
        (
            "compile",
            throughput
            + ["--amp", "bf16", "--compile", "--compile-mode", "reduce-overhead" if cuda else "default"]
            + ["--json", str(out / "throughput_compiled_bf16.json")],
            1.0,
        ),
    ]
    record = {
        **provenance("benchmarks/gpu_check.py", argv, args.device, args.preset),
        "steps": [],
        "budget_s": args.budget_s,
    }
    if cuda:
        record["cuda"] = {"torch_cuda": torch.version.cuda, "capability": list(torch.cuda.get_device_capability())}
    deadline = time.perf_counter() + args.budget_s
    for name, command, cap in steps:
        if ("learn" if name.startswith("learn") else name) in args.skip:
            continue
        left = deadline - time.perf_counter()
        if left < 20:
            record["steps"].append({"name": name, "status": "not run: the budget was spent", "seconds": 0.0})
        else:
            record["steps"].append(_step(name, command, min(cap * args.budget_s, left), env))
        write_record(out / "gpu_check.json", record)
    results = record["steps"]
    print(f"\n{'step':<22} {'status':<28} seconds")
    for result in results:
        print(f"{result['name']:<22} {result['status']:<28} {result['seconds']:7.0f}")
    print(f"Wrote {out / 'gpu_check.json'}")
    return 0 if all(result["status"] == "passed" for result in results) else 1


if __name__ == "__main__":
    sys.exit(main())
