"""Training throughput of MWM and DreamerV2 side by side, against the device's matmul ceiling.

    python benchmarks/throughput.py --algos mwm dreamerv2 --preset metaworld --iterations 3 --device cpu \\
        [--amp none bf16 fp16] [--compile [--compile-mode reduce-overhead]] [--no-tune-malloc] [--products] \\
        --json benchmarks/results/throughput_cpu.json

Builds both agents on the same device through the real training path (the algorithm's
``_train_iteration``: replay sampling, one transfer per batch, the AE / world-model / actor-critic
updates), fills the replay with synthetic 64x64 episodes, warms up until the heap has stopped growing
(:func:`warm_up`), and times each component (synchronising the device). Counts the FLOPs of one
iteration with ``FlopCounterMode`` and measures the matmul ceiling (2048^2 in the dtype in use) to
report the fraction of it reached. ``--products`` (CPU) profiles one more iteration and splits each
update's time into products (forward, weight gradients, input gradients, with their GFLOP/s) and the
rest (:func:`product_breakdown`).
"""

from __future__ import annotations

import argparse
import math
import pathlib
import resource
import statistics
import sys
import time
from collections import defaultdict

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from torch.utils.flop_counter import FlopCounterMode, bmm_flop, flop_registry, register_flop_formula, sdpa_flop_count

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))  # ablations.py, beside this script

from ablations import VARIANTS, variant_overrides  # noqa: E402

from sb3_mwm import ALGORITHMS  # noqa: E402
from sb3_mwm.benchmarking import command_line, environment_record, write_record  # noqa: E402
from sb3_mwm.common.policies import AMP_DTYPES, COMPILE_MODES


def _register_flop_formulas() -> None:
    """Teach ``FlopCounterMode`` the products it skips here (it counts unknown ops as zero FLOPs).

    The oneDNN linear ops of the fused CPU ViT paths; the in-place ``baddbmm_`` of the CPU
    half-precision attention (scores, dq, dk); and PyTorch's CPU flash attention, which fp32 attention
    takes on CPU. Attention is counted as the model's products (two forward, four backward), as for
    the bf16 path's explicit products: the flash kernel's recomputation of the scores in its backward
    is not model work, so every attention path counts the same FLOPs.
    """
    packet = getattr(getattr(torch.ops, "mkldnn", None), "_linear_pointwise", None)
    if packet is not None and packet not in flop_registry:

        @register_flop_formula(packet)
        def _linear_pointwise_flop(x_shape, second, third, *args, out_shape=None, **kwargs) -> int:
            # (X, W, B, attr, ...) or, for the ``binary`` overload, (X, other, W, B, attr).
            weight = third if third is not None and len(third) == 2 else second
            return 2 * math.prod(x_shape[:-1]) * weight[0] * weight[1]

    if torch.ops.aten.baddbmm_ not in flop_registry:

        @register_flop_formula(torch.ops.aten.baddbmm_)
        def _baddbmm_inplace_flop(self_shape, a_shape, b_shape, out_shape=None, **kwargs) -> int:
            return bmm_flop(a_shape, b_shape)

    forward = getattr(torch.ops.aten, "_scaled_dot_product_flash_attention_for_cpu", None)
    if forward is not None and forward not in flop_registry:

        @register_flop_formula(forward)
        def _cpu_flash_attention_flop(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
            return sdpa_flop_count(query_shape, key_shape, value_shape)

    backward = getattr(torch.ops.aten, "_scaled_dot_product_flash_attention_for_cpu_backward", None)
    if backward is not None and backward not in flop_registry:

        @register_flop_formula(backward)
        def _cpu_flash_attention_backward_flop(grad_shape, query_shape, key_shape, value_shape, *args, **kwargs) -> int:
            # dv and dp mirror the forward's p v, dq and dk its q k^T: twice the forward's products.
            return 2 * sdpa_flop_count(query_shape, key_shape, value_shape)


_register_flop_formulas()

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


def update_hours_of_a_run(iteration_ms: float, ae_ms: float, model_ms: float, config, env_steps: int) -> float:
    """Hours of training updates in a run of ``env_steps`` env steps: MWM's ``ae_init_updates`` AE-only
    updates (DreamerV2's ``pretrain_updates`` world-model and actor-critic updates) after the
    ``learning_starts`` random policy steps, then one iteration every ``train_every`` policy steps (env
    stepping and acting not included)."""
    iterations = max(0.0, env_steps / ACTION_REPEAT - config.learning_starts) / config.train_every
    start = config.ae_init_updates * ae_ms if ae_ms else config.pretrain_updates * model_ms
    return (iterations * iteration_ms + start) / 1000 / 3600


def _minor_faults() -> int:
    """Minor page faults of this process so far (a fresh page of heap the kernel had to zero-fill)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def warm_up(models: list, minimum: int, maximum: int, fault_tolerance: int = 4096) -> int:
    """Run rounds of one training iteration per model until the process's heap has stopped growing.

    The first iterations of a run are slower than the rest: the allocator's heap grows (on CPU each
    new page is a page fault) until freed blocks can serve every request. Timing starts once a round
    needed fewer than ``fault_tolerance`` new pages (16 MiB) per model, after at least ``minimum`` and
    at most ``maximum`` rounds; returns the rounds run. A long run spends nearly all its time in that
    steady state.
    """
    for done in range(1, max(minimum, maximum, 1) + 1):
        faults = _minor_faults()
        for model in models:
            model._train_iteration(defaultdict(float))
        if done >= minimum and _minor_faults() - faults < fault_tolerance * len(models):
            break
    return done


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def build(name: str, amp: str, args):
    """A paper-size (or ``--preset``) agent with a replay of synthetic episodes, ready to train: ``name`` is
    an algorithm or one of ``benchmarks/ablations.py``'s variants (its config changes applied)."""
    algorithm = ALGORITHMS[VARIANTS[name][0]]
    overrides = {**variant_overrides(name, args.preset, {}), "amp": amp}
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
    return model


def measure(runs: dict[tuple[str, str], object], args) -> dict[tuple[str, str], dict]:
    """Timings, FLOPs and memory of each (algorithm, amp) model's training iteration.

    The models are timed in turn, one iteration each per round, and each round also measures the
    matmul ceiling of every dtype in use: a machine whose speed drifts (a shared VM) then slows all of
    them alike, so their ratios hold. Iteration times are medians over the rounds.
    """
    device = next(iter(runs.values())).device
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    warmup = warm_up(list(runs.values()), args.warmup, args.max_warmup)
    amps = sorted({amp for _, amp in runs})
    per_iteration = {key: [] for key in runs}
    parts = {key: defaultdict(float) for key in runs}
    faults = dict.fromkeys(runs, 0)
    ceilings = {amp: [] for amp in amps}
    for _ in range(args.iterations):
        for key, model in runs.items():
            _sync(device)
            before, start = _minor_faults(), time.perf_counter()
            model._train_iteration(parts[key])
            model.policy.check_finite()  # as ``train`` does once per call: the updates' only sync
            _sync(device)
            per_iteration[key].append(1000 * (time.perf_counter() - start))
            faults[key] += _minor_faults() - before
        for amp in amps:
            ceilings[amp].append(matmul_gflops(device, AMP_DTYPES[amp] or torch.float32, size=args.ceiling_size))
    results = {}
    for key, model in runs.items():
        with FlopCounterMode(display=False) as counter:
            model._train_iteration(defaultdict(float))
        tflop = counter.get_total_flops() / 1e12
        iteration_ms = statistics.median(per_iteration[key])
        ceiling = statistics.median(ceilings[key[1]])
        ae_ms = parts[key].get("ae", 0.0) / args.iterations
        wm_ms, ac_ms = parts[key]["model"] / args.iterations, parts[key]["behavior"] / args.iterations
        results[key] = {
            "iteration_ms": iteration_ms,
            "iteration_ms_per_round": per_iteration[key],
            "ae_ms": ae_ms,
            "wm_ms": wm_ms,
            "ac_ms": ac_ms,
            "tflop_per_iteration": tflop,
            "achieved_gflops": tflop * 1e3 / (iteration_ms / 1000),
            "fraction_of_ceiling": tflop * 1e3 / (iteration_ms / 1000) / ceiling,
            "peak_mem_mb": (
                torch.cuda.max_memory_allocated(device) / 2**20
                if device.type == "cuda"
                else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # the process so far
            ),
            "warmup_iterations": warmup,
            "minor_faults_per_iteration": faults[key] / args.iterations,
            "update_hours_per_500k_env_steps": update_hours_per_500k_env_steps(iteration_ms, model.config),
            "update_hours_of_a_run": update_hours_of_a_run(
                iteration_ms, ae_ms, wm_ms + ac_ms, model.config, args.run_env_steps
            ),
            "run_env_steps": args.run_env_steps,
            "matmul_gflops": ceiling,
            "parameters": sum(p.numel() for p in model.policy.parameters()),
        }
        if args.products:
            results[key]["products"] = product_breakdown(model)
            _print_products(key, results[key]["products"])
    return results


# Matrix multiplications (leaf ops) and fused attention in a CPU profile; convolutions are taken whole
# (``aten::convolution`` and ``aten::convolution_backward`` with everything they call).
MATMUL_OPS = frozenset(
    {"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::baddbmm_", "mkldnn::_linear_pointwise"}
)
ATTENTION_OPS = frozenset(
    {"aten::_scaled_dot_product_flash_attention_for_cpu", "aten::_scaled_dot_product_flash_attention_for_cpu_backward"}
)
CONVOLUTION_OPS = frozenset({"aten::convolution", "aten::convolution_backward"})
PARTS = {"sb3_mwm.ae": "ae", "sb3_mwm.model": "wm", "sb3_mwm.behavior": "ac"}
PRODUCTS_ON_CPU_ONLY = "--products reads CPU op times; on CUDA, profile with torch.profiler's CUDA activity"


def _matmul_shape(name: str, shapes: list) -> tuple[int, int, int, int] | None:
    """(batch, M, K, N) of a matrix-multiplication op from its recorded input shapes, else None."""
    mats = [list(shape) for shape in shapes if isinstance(shape, (list, tuple)) and len(shape) >= 2]
    if name == "mkldnn::_linear_pointwise" and mats:  # (X, W, B, ...) or binary (X, other, W, B, ...)
        x, weight = mats[0], mats[-1]
        return 1, math.prod(x[:-1]), weight[1], weight[0]
    if name in ("aten::mm", "aten::addmm") and len(mats) >= 2:
        (m, k), (_, n) = mats[-2][-2:], mats[-1][-2:]
        return 1, m, k, n
    if name in ("aten::bmm", "aten::baddbmm", "aten::baddbmm_") and len(mats) >= 2:
        (b, m, k), (_, _, n) = mats[-2][-3:], mats[-1][-3:]
        return b, m, k, n
    return None


def _attention_flop(name: str, shapes: list) -> int:
    """FLOPs of a CPU flash-attention op (forward: q, k, v, ...; backward: grad, q, k, v, ...), as counted."""
    if name.endswith("_backward"):
        return 2 * sdpa_flop_count(shapes[1], shapes[2], shapes[3])
    return sdpa_flop_count(shapes[0], shapes[1], shapes[2])


def _convolution_flop(name: str, shapes: list, args: list) -> int:
    """FLOPs of an ``aten::convolution`` / ``aten::convolution_backward`` from its shapes and arguments."""
    if name == "aten::convolution":  # (input, weight, bias, stride, padding, dilation, transposed, ...)
        x, weight = shapes[0], shapes[1]
        stride, padding, dilation, transposed = args[3], args[4], args[5], args[6]
        if transposed:  # every input pixel meets the whole kernel
            return 2 * math.prod(x) * math.prod(weight[1:])
        spatial = [
            (size + 2 * pad - dil * (k - 1) - 1) // st + 1
            for size, k, st, pad, dil in zip(x[2:], weight[2:], stride, padding, dilation, strict=True)
        ]
        return 2 * x[0] * weight[0] * math.prod(spatial) * math.prod(weight[1:])
    # (grad_output, input, weight, bias_sizes, stride, padding, dilation, transposed, output_padding,
    # groups, output_mask): the input and weight gradients each cost one forward pass.
    grad_output, x, weight = shapes[0], shapes[1], shapes[2]
    transposed, mask = args[7], args[10]
    one_pass = 2 * math.prod(x if transposed else grad_output) * math.prod(weight[1:])
    return one_pass * (int(bool(mask[0])) + int(bool(mask[1])))


REST_OPS = 12
"""Op kinds of the time outside the products kept per update, the largest first."""


def product_breakdown(model) -> dict[str, dict]:
    """Where one training iteration's CPU time goes: products against everything else, per update.

    Profiles one ``_train_iteration`` (op self times, so nothing is counted twice) and attributes each
    op to the update whose ``sb3_mwm.<name>`` scope it ran in (``other``: replay sampling, transfers)
    and to the backward pass if autograd's engine ran it. Products (matrix multiplications,
    convolutions with all they call, fused attention) are split into the forward ones, the backward
    matrix products that reduce over the rows (inner dimension larger than both outer ones: the weight
    gradients of the large layers) and the other backward ones (input gradients; convolutions'
    backward, which computes both). TFLOP count matrix products, convolutions and fused attention, as
    ``FlopCounterMode`` counts them here (:func:`_register_flop_formulas`).
    """
    if model.device.type != "cpu":
        raise ValueError(PRODUCTS_ON_CPU_ONLY)
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU], record_shapes=True) as prof:
        model._train_iteration(defaultdict(float))
    parts: dict[str, dict] = {}
    for event in prof.events():
        part, backward, convolution, parent = "other", False, None, event.cpu_parent
        while parent is not None:
            part = PARTS.get(parent.name, part) if part == "other" else part
            backward = backward or parent.name.startswith("autograd::engine::evaluate_function")
            convolution = convolution or (parent if parent.name in CONVOLUTION_OPS else None)
            parent = parent.cpu_parent
        record = parts.setdefault(part, defaultdict(float))
        seconds = event.self_cpu_time_total / 1e6
        record["seconds"] += seconds
        shape, flop = None, 0
        if event.name in CONVOLUTION_OPS and convolution is None:
            flop = _convolution_flop(event.name, event.input_shapes, event.concrete_inputs)
        elif event.name in MATMUL_OPS and convolution is None:
            shape = _matmul_shape(event.name, event.input_shapes)
            flop = 2 * math.prod(shape) if shape is not None else 0
        elif event.name in ATTENTION_OPS and convolution is None:
            flop = _attention_flop(event.name, event.input_shapes)
        elif convolution is None:
            ops = record.setdefault("ops", defaultdict(float))
            ops[event.name] += seconds  # not a product: the rest, by op kind
            continue
        if not backward:
            kind = "forward"
        elif shape is not None and shape[2] > max(shape[1], shape[3]):
            kind = "backward_weight"
        else:
            kind = "backward_other"
        record["product_seconds"] += seconds
        record[f"{kind}_seconds"] += seconds
        record[f"{kind}_tflop"] += flop / 1e12
    out = {}
    for part, record in parts.items():
        out[part] = {"seconds": record["seconds"], "product_seconds": record["product_seconds"]}
        out[part]["other_seconds"] = record["seconds"] - record["product_seconds"]
        ops = sorted(record.get("ops", {}).items(), key=lambda item: -item[1])
        out[part]["rest_by_op"] = dict(ops[:REST_OPS])
        for kind in ("forward", "backward_weight", "backward_other"):
            seconds, tflop = record[f"{kind}_seconds"], record[f"{kind}_tflop"]
            out[part][kind] = {"seconds": seconds, "tflop": tflop, "gflops": tflop * 1e3 / seconds if seconds else 0.0}
    return out


def _print_products(key: tuple[str, str], breakdown: dict[str, dict]) -> None:
    algo, amp = key
    print(f"{algo} ({amp}): one profiled iteration, seconds (GFLOP/s of its matrix products)")
    print(f"{'part':<6} {'total':>7} {'products':>9} {'forward':>16} {'bwd weight':>16} {'bwd other':>16} {'rest':>7}")
    for part in ("ae", "wm", "ac", "other"):
        if part not in breakdown:
            continue
        r = breakdown[part]
        kinds = " ".join(
            f"{r[k]['seconds']:7.2f} ({r[k]['gflops']:5.0f})" for k in ("forward", "backward_weight", "backward_other")
        )
        print(f"{part:<6} {r['seconds']:7.2f} {r['product_seconds']:9.2f} {kinds} {r['other_seconds']:7.2f}")
    for part in ("ae", "wm", "ac", "other"):
        if breakdown.get(part, {}).get("rest_by_op"):
            ops = ", ".join(
                f"{name.removeprefix('aten::')} {sec:.2f}" for name, sec in breakdown[part]["rest_by_op"].items()
            )
            print(f"  rest of {part} by op (s): {ops}")


def _report(results: dict[str, dict], amp: str, args) -> dict:
    first = results[args.algos[0]]
    report = {
        **results,
        "device": args.device,
        "matmul_gflops": first["matmul_gflops"],
        "preset": args.preset,
        "amp": amp,
        "compile": args.compile,
        "compile_mode": args.compile_mode if args.compile else None,
        "tune_malloc": not args.no_tune_malloc,
        "iterations": args.iterations,
    }
    if "mwm" in results and "dreamerv2" in results:
        report["mwm_over_dreamerv2"] = results["mwm"]["iteration_ms"] / results["dreamerv2"]["iteration_ms"]
    return report


def _print_table(report: dict, args) -> None:
    amp = report["amp"]
    columns = ["iter ms", "ae ms", "wm ms", "ac ms", "TFLOP", "GFLOP/s", "of ceil", "MB", "warm-up"]
    width = max(10, *(len(algo) for algo in args.algos))
    print(f"{amp:<{width}} " + " ".join(f"{c:>9}" for c in columns))
    for algo in args.algos:
        r = report[algo]
        values = [r["iteration_ms"], r["ae_ms"], r["wm_ms"], r["ac_ms"]]
        extra = [f"{r['tflop_per_iteration']:9.2f}", f"{r['achieved_gflops']:9.0f}", f"{r['fraction_of_ceiling']:9.2f}"]
        extra += [f"{r['peak_mem_mb']:9.0f}", f"{r['warmup_iterations']:9d}"]
        print(f"{algo:<{width}} " + " ".join(f"{v:9.0f}" for v in values) + " " + " ".join(extra))
    print(f"matmul ceiling ({amp if amp != 'none' else 'fp32'}): {report['matmul_gflops']:.0f} GFLOP/s")
    if "mwm_over_dreamerv2" in report:
        print(f"MWM / DreamerV2 iteration time: {report['mwm_over_dreamerv2']:.2f} (paper: 1.57)")
    for algo in args.algos:
        run = report[algo]
        hours = run["update_hours_per_500k_env_steps"]
        print(f"{algo}: {hours:.1f} h of updates per 500K env steps (paper, MWM on a GPU: 5.5 h in all)")
        print(f"{algo}: {run['update_hours_of_a_run']:.2f} h of updates in a {run['run_env_steps']}-env-step run")


def write_report(path: str | None, report: dict) -> None:
    """The report as JSON at ``path`` (its folder made), if a path was given."""
    if path:
        print(f"Wrote {write_record(path, report)}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--algos",
        nargs="+",
        default=["mwm", "dreamerv2"],
        choices=sorted(VARIANTS),
        help="algorithms or benchmarks/ablations.py variants (e.g. mwm mwm-paper-ratios), timed in turn",
    )
    parser.add_argument("--preset", default="metaworld")
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1, help="warm-up rounds (one iteration per model) at least")
    parser.add_argument(
        "--max-warmup",
        type=int,
        default=10,
        help="warm-up rounds at most: warming goes on until a round grows the heap by < 16 MiB per model",
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--amp",
        nargs="+",
        choices=list(AMP_DTYPES),
        default=["none"],
        help="fp16: CUDA only; several (e.g. none bf16) are timed in turn in one process and compared",
    )
    parser.add_argument("--compile", action="store_true", help="torch.compile the update's modules")
    parser.add_argument("--compile-mode", choices=COMPILE_MODES, default="default", help="reduce-overhead: CUDA graphs")
    parser.add_argument(
        "--no-tune-malloc", action="store_true", help="leave glibc's malloc as it is (the 'before' measurement)"
    )
    parser.add_argument(
        "--products",
        action="store_true",
        help="CPU: profile one more iteration and split its time into products (forward, weight and input "
        "gradients, with their GFLOP/s) and everything else, per update",
    )
    parser.add_argument(
        "--run-env-steps",
        type=int,
        default=50_000,
        help="env steps of the run whose update hours are reported (the AE-only start and every iteration)",
    )
    parser.add_argument("--episodes", type=int, default=4, help="synthetic episodes in the replay")
    parser.add_argument("--episode-length", type=int, default=250)
    parser.add_argument("--json", default=None)
    parser.add_argument(
        "--ceiling-size",
        type=int,
        default=2048,
        help="side of the square matmul that measures the ceiling (tests: small)",
    )
    args = parser.parse_args(argv)
    if args.products and torch.device(args.device).type != "cpu":
        parser.error(PRODUCTS_ON_CPU_ONLY)  # before minutes of building models
    amps = list(dict.fromkeys(args.amp))
    runs = {(algo, amp): build(algo, amp, args) for amp in amps for algo in args.algos}
    results = measure(runs, args)
    reports = {amp: _report({algo: results[algo, amp] for algo in args.algos}, amp, args) for amp in amps}
    for report in reports.values():
        _print_table(report, args)
    if len(amps) == 1:
        report = {**reports[amps[0]], **environment_record(args.device, args.preset)}
    else:
        # One process, rounds interleaved: the speed-ups are measured under the same machine conditions.
        report = {"runs": reports, **environment_record(args.device, args.preset)}
        if "none" in amps:
            report["speedup_over_fp32"] = {
                amp: {
                    algo: results[algo, "none"]["iteration_ms"] / results[algo, amp]["iteration_ms"]
                    for algo in args.algos
                }
                for amp in amps
                if amp != "none"
            }
            for amp, speedups in report["speedup_over_fp32"].items():
                print(f"{amp} over fp32: " + ", ".join(f"{algo} {x:.2f}x" for algo, x in speedups.items()))
    report["command"] = command_line("benchmarks/throughput.py", argv)
    write_report(args.json, report)


if __name__ == "__main__":
    main()
