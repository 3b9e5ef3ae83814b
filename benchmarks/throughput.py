"""Training throughput of MWM and DreamerV2 side by side, against the device's matmul ceiling.

    python benchmarks/throughput.py --algos mwm dreamerv2 --preset metaworld --iterations 3 --device cpu \\
        [--amp none|bf16|fp16] [--compile [--compile-mode reduce-overhead]] [--no-tune-malloc] \\
        --json benchmarks/results/throughput_cpu_fp32.json

Builds both agents on the same device through the real training path (the algorithm's
``_train_iteration``: replay sampling, one transfer per batch, the AE / world-model / actor-critic
updates), fills the replay with synthetic 64x64 episodes, warms up until the heap has stopped growing
(:func:`warm_up`), and times each component (synchronising the device). Counts the FLOPs of one
iteration with ``FlopCounterMode`` and measures the matmul ceiling (2048^2 in the dtype in use) to
report the fraction of it reached.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import resource
import time
from collections import defaultdict

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from torch.utils.flop_counter import FlopCounterMode

from sb3_mwm import MWM, DreamerV2
from sb3_mwm.benchmarking import environment_record
from sb3_mwm.common.policies import AMP_DTYPES, COMPILE_MODES

ACTION_REPEAT = 2  # env steps per policy step in every suite's protocol (SPEC)


class SyntheticPixels(gym.Env):
    """64x64 frames of noise with random rewards: the benchmark only needs the shapes."""

    def __init__(self):
        self.observation_space = spaces.Box(0, 255, (64, 64, 3), np.uint8)
        self.action_space = spaces.Box(-1, 1, (4,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.np_random.integers(0, 256, (64, 64, 3), dtype=np.uint8), {}

    def step(self, action):
        return self.np_random.integers(0, 256, (64, 64, 3), dtype=np.uint8), 0.0, False, False, {}


def fill_replay(model, episodes: int, length: int, seed: int = 0) -> None:
    """Synthetic episodes straight into the model's replay (uint8 frames, random actions and rewards)."""
    rng = np.random.default_rng(seed)
    model.replay_buffer = model._make_replay_buffer()
    buffer = model.replay_buffer
    for _ in range(episodes):
        obs = rng.integers(0, 256, (1, 3, 64, 64), dtype=np.uint8)
        for step in range(length):
            next_obs = rng.integers(0, 256, (1, 3, 64, 64), dtype=np.uint8)
            done = np.array([step == length - 1])
            buffer.add(
                obs, next_obs, rng.uniform(-1, 1, (1, 4)), rng.random(1), done, [{"TimeLimit.truncated": bool(done[0])}]
            )
            obs = next_obs


def matmul_gflops(
    device: torch.device, dtype: torch.dtype, size: int = 2048, repeats: int = 10, rounds: int = 3
) -> float:
    """The device's dense matmul throughput in GFLOP/s: the best of ``rounds`` timings (a peak, so the
    fastest round is the estimate; slower ones measure interference)."""
    a = torch.randn(size, size, device=device, dtype=dtype)
    b = torch.randn(size, size, device=device, dtype=dtype)
    for _ in range(2):
        a @ b
    best = 0.0
    for _ in range(rounds):
        _sync(device)
        start = time.perf_counter()
        for _ in range(repeats):
            a @ b
        _sync(device)
        best = max(best, 2 * size**3 * repeats / (time.perf_counter() - start) / 1e9)
    return best


def update_hours_per_500k_env_steps(iteration_ms: float, config) -> float:
    """Hours of training updates per 500K env steps: 500K / action repeat policy steps, one iteration
    every ``train_every`` of them (env stepping and acting not included)."""
    iterations = 500_000 / ACTION_REPEAT / config.train_every
    return iterations * iteration_ms / 1000 / 3600


def _minor_faults() -> int:
    """Minor page faults of this process so far (a fresh page of heap the kernel had to zero-fill)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def warm_up(model, minimum: int, maximum: int, fault_tolerance: int = 4096) -> int:
    """Run training iterations until the process's heap has stopped growing; returns how many ran.

    The first iterations of a run are slower than the rest: the allocator's heap grows (on CPU each
    new page is a page fault) until freed blocks can serve every request. Timing starts once an
    iteration needed fewer than ``fault_tolerance`` new pages (16 MiB), after at least ``minimum``
    and at most ``maximum`` iterations. A long run spends nearly all its time in that steady state.
    """
    for done in range(1, max(minimum, maximum, 1) + 1):
        faults = _minor_faults()
        model._train_iteration(defaultdict(float))
        if done >= minimum and _minor_faults() - faults < fault_tolerance:
            break
    return done


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def measure(algo: str, args) -> dict:
    """Timings, FLOPs and memory of one algorithm's training iteration."""
    algorithm = {"mwm": MWM, "dreamerv2": DreamerV2}[algo]
    overrides = {"amp": args.amp}
    if args.compile:
        overrides.update(compile=True, compile_mode=args.compile_mode)
    model = algorithm(
        SyntheticPixels(),
        preset=args.preset,
        device=args.device,
        replay_storage="memory",
        buffer_size=args.episodes * (args.episode_length + 1),
        log_update_time=True,
        tune_malloc=not args.no_tune_malloc,
        **overrides,
    )
    model.policy.set_training_mode(True)
    fill_replay(model, args.episodes, args.episode_length)
    model.ae_initialized = True
    device = model.device
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    warmup = warm_up(model, args.warmup, args.max_warmup)
    timings: dict[str, float] = defaultdict(float)
    _sync(device)
    faults = _minor_faults()
    start = time.perf_counter()
    for _ in range(args.iterations):
        model._train_iteration(timings)
        model.policy.check_finite()  # as ``train`` does once per call: the updates' only sync
    _sync(device)
    iteration_ms = 1000 * (time.perf_counter() - start) / args.iterations
    faults = (_minor_faults() - faults) / args.iterations
    with FlopCounterMode(display=False) as counter:
        model._train_iteration(defaultdict(float))
    tflop = counter.get_total_flops() / 1e12
    if device.type == "cuda":
        peak_mb = torch.cuda.max_memory_allocated(device) / 2**20
    else:
        peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # the process so far
    dtype = AMP_DTYPES[args.amp] or torch.float32
    ceiling = matmul_gflops(device, dtype)
    return {
        "iteration_ms": iteration_ms,
        "ae_ms": timings.get("ae", 0.0) / args.iterations,
        "wm_ms": timings["model"] / args.iterations,
        "ac_ms": timings["behavior"] / args.iterations,
        "tflop_per_iteration": tflop,
        "achieved_gflops": tflop * 1e3 / (iteration_ms / 1000),
        "fraction_of_ceiling": tflop * 1e3 / (iteration_ms / 1000) / ceiling,
        "peak_mem_mb": peak_mb,
        "warmup_iterations": warmup,
        "minor_faults_per_iteration": faults,
        "update_hours_per_500k_env_steps": update_hours_per_500k_env_steps(iteration_ms, model.config),
        "matmul_gflops": ceiling,
        "parameters": sum(p.numel() for p in model.policy.parameters()),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", nargs="+", default=["mwm", "dreamerv2"], choices=["mwm", "dreamerv2"])
    parser.add_argument("--preset", default="metaworld")
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1, help="warm-up iterations at least")
    parser.add_argument(
        "--max-warmup",
        type=int,
        default=10,
        help="warm-up iterations at most: warming goes on until an iteration grows the heap by < 16 MiB",
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--amp", choices=list(AMP_DTYPES), default="none", help="fp16: CUDA only")
    parser.add_argument("--compile", action="store_true", help="torch.compile the update's modules")
    parser.add_argument("--compile-mode", choices=COMPILE_MODES, default="default", help="reduce-overhead: CUDA graphs")
    parser.add_argument(
        "--no-tune-malloc", action="store_true", help="leave glibc's malloc as it is (the 'before' measurement)"
    )
    parser.add_argument("--episodes", type=int, default=4, help="synthetic episodes in the replay")
    parser.add_argument("--episode-length", type=int, default=250)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    results = {algo: measure(algo, args) for algo in args.algos}
    first = results[args.algos[0]]
    report = {
        **results,
        "device": args.device,
        "matmul_gflops": first["matmul_gflops"],
        "preset": args.preset,
        "amp": args.amp,
        "compile": args.compile,
        "compile_mode": args.compile_mode if args.compile else None,
        "tune_malloc": not args.no_tune_malloc,
        "iterations": args.iterations,
        **environment_record(args.device, args.preset),
    }
    if "mwm" in results and "dreamerv2" in results:
        report["mwm_over_dreamerv2"] = results["mwm"]["iteration_ms"] / results["dreamerv2"]["iteration_ms"]
    columns = ["iter ms", "ae ms", "wm ms", "ac ms", "TFLOP", "GFLOP/s", "of ceil", "MB", "warm-up"]
    print(f"{'':<10} " + " ".join(f"{c:>9}" for c in columns))
    for algo, r in results.items():
        values = [r["iteration_ms"], r["ae_ms"], r["wm_ms"], r["ac_ms"]]
        extra = [f"{r['tflop_per_iteration']:9.2f}", f"{r['achieved_gflops']:9.0f}", f"{r['fraction_of_ceiling']:9.2f}"]
        extra += [f"{r['peak_mem_mb']:9.0f}", f"{r['warmup_iterations']:9d}"]
        print(f"{algo:<10} " + " ".join(f"{v:9.0f}" for v in values) + " " + " ".join(extra))
    print(f"matmul ceiling ({args.amp if args.amp != 'none' else 'fp32'}): {first['matmul_gflops']:.0f} GFLOP/s")
    if "mwm_over_dreamerv2" in report:
        print(f"MWM / DreamerV2 iteration time: {report['mwm_over_dreamerv2']:.2f} (paper: 1.57)")
    for algo, r in results.items():
        hours = r["update_hours_per_500k_env_steps"]
        print(f"{algo}: {hours:.1f} h of updates per 500K env steps (paper, MWM on a GPU: 5.5 h in all)")
    if args.json:
        pathlib.Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(args.json).write_text(json.dumps(report, indent=1))
        print(f"Wrote {args.json}")


if __name__ == "__main__":
    main()
