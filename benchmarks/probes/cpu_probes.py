"""Candidate speed-ups of the `small` iteration on the CPU at hand, each measured against what runs now.

    OMP_NUM_THREADS=1 python benchmarks/probes/cpu_probes.py --preset small [--probes gemm attention deconv variants] \\
        --json benchmarks/results/cpu_probes_skylake.json

One thread, glibc's allocator tuned as in training (:func:`tune_cpu_malloc`). Each probe prints a table
and goes into the JSON with the machine's record:

- ``gemm``: the preset's dense products (rows = batch x length x tokens) forward (x W^T), input gradient
  (g W) and weight gradient (g^T x) on torch's default GEMM (MKL), oneDNN's linear and numpy's BLAS.
- ``attention``: the ViTs' attention at the preset's shapes, PyTorch's fp32 flash kernel against the
  explicit products (two batched products and a softmax, the CPU half-precision path run in fp32).
- ``deconv``: DreamerV2's transposed convolutions at the preset's batch, as they run, against the same
  layer as one stride-1 convolution and a pixel shuffle (sub-pixel form; values equal within fp32).
- ``variants``: whole MWM iterations, interleaved round by round in one process: eager against
  ``compile=True``, and with denormals flushed; the feature pass over the world-model batch whole
  against in chunks of frames (bit-identical).
- ``decoder``: whole DreamerV2 iterations and its decoder's forward + backward alone, interleaved, with
  the transposed convs' sub-pixel forward (``ConvDecoder.subpixel_forward``, the default) and without.

Best-of-``--repeats`` for the kernels; medians for the iterations (the machine's speed drifts, so
compare only figures measured in one process).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys
import time
from collections import defaultdict
from functools import partial

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(pathlib.Path(__file__).parents[1]))
import throughput  # noqa: E402  (the benchmark's synthetic replay and model builder)

from sb3_mwm.benchmarking import command_line, environment_record  # noqa: E402
from sb3_mwm.common.config import MWMConfig, get_config  # noqa: E402
from sb3_mwm.common.layers import Attention, _CPUHalfAttention  # noqa: E402
from sb3_mwm.common.utils import tune_cpu_malloc  # noqa: E402
from sb3_mwm.dreamerv2.networks import conv_transpose_subpixel, subpixel_weight  # noqa: E402

PROBES = ("gemm", "attention", "deconv", "variants", "decoder")


def best_ms(fn, repeats: int) -> float:
    """The fastest of ``repeats`` calls after two warm-up calls, in milliseconds."""
    fn()
    fn()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best * 1e3


def _forward_backward(fn, grad: torch.Tensor) -> None:
    fn().backward(grad)


def gemm_shapes(config: MWMConfig) -> list[tuple[int, int, int]]:
    """(rows, in, out) of the preset's largest dense products: the AE feature pass, the token ViTs, the GRU."""
    frames, tokens = config.batch_size * config.batch_length, 1 + config.grid**2
    ae, wm, hidden = config.ae_width, config.wm_width, int(config.ae_width * config.mlp_ratio)
    rows = frames * tokens
    return [
        (rows, ae, 3 * ae),
        (rows, ae, hidden),
        (rows, hidden, ae),
        (rows, wm, int(wm * config.mlp_ratio)),
        (rows, int(wm * config.mlp_ratio), wm),
        (frames, 2 * config.deter, 3 * config.deter),
    ]


def probe_gemm(config: MWMConfig, repeats: int) -> list[dict]:
    rows = []
    for m, k, n in gemm_shapes(config):
        x, w, b, g = torch.randn(m, k), torch.randn(n, k), torch.randn(n), torch.randn(m, n)
        xn, wn, gn = x.numpy(), w.numpy(), g.numpy()
        gflop = 2 * m * k * n / 1e9
        times = {
            "forward_mkl": best_ms(partial(torch.addmm, b, x, w.t()), repeats),
            "forward_onednn": best_ms(partial(torch.ops.mkldnn._linear_pointwise, x, w, b, "none", [], ""), repeats),
            "forward_numpy": best_ms(partial(np.matmul, xn, wn.T), repeats),
            "input_grad_mkl": best_ms(partial(torch.mm, g, w), repeats),
            "input_grad_numpy": best_ms(partial(np.matmul, gn, wn), repeats),
            "weight_grad_mkl": best_ms(partial(torch.mm, g.t(), x), repeats),
            "weight_grad_numpy": best_ms(partial(np.matmul, gn.T, xn), repeats),
        }
        row = {"shape": [m, k, n], "gflops": {name: gflop / ms * 1e3 for name, ms in times.items()}}
        rows.append(row)
        print(f"{m}x{k}->{n}: " + "  ".join(f"{name} {v:.0f}" for name, v in row["gflops"].items()), flush=True)
    return rows


def probe_attention(config: MWMConfig, repeats: int) -> list[dict]:
    frames, tokens = config.batch_size * config.batch_length, 1 + config.grid**2
    cases = [
        ("AE encoder (feature pass)", frames, tokens, config.ae_width, config.ae_heads),
        ("world-model encoder", frames, tokens, config.wm_width, config.wm_heads),
        ("world-model decoder", frames, tokens + 1, config.wm_width, config.wm_decoder_heads),
        ("AE update", config.ae_batch_size, tokens + 1, config.ae_decoder_width, config.ae_decoder_heads),
    ]
    rows = []
    for name, batch, n, width, heads in cases:
        attention = Attention(width, heads)
        qkv = torch.randn(batch, n, 3 * width, requires_grad=True)
        grad = torch.randn(batch, n, width)

        def flash(qkv=qkv, attention=attention):
            return attention.merge_heads(F.scaled_dot_product_attention(*attention.split_heads(qkv)))

        def explicit(qkv=qkv, heads=heads):
            return _CPUHalfAttention.apply(qkv, heads)

        with torch.no_grad():
            difference = (flash() - explicit()).abs().max().item()
        times = {}
        for label, fn in (("flash", flash), ("explicit", explicit)):
            with torch.no_grad():
                times[f"{label}_forward_ms"] = best_ms(fn, repeats)
            times[f"{label}_forward_backward_ms"] = best_ms(partial(_forward_backward, fn, grad), repeats)
        row = {"case": name, "shape": [batch, heads, n, width // heads], **times, "max_abs_difference": difference}
        rows.append(row)
        print(
            f"{name} {row['shape']}: flash {times['flash_forward_ms']:.0f} / {times['flash_forward_backward_ms']:.0f}"
            f" ms, explicit {times['explicit_forward_ms']:.0f} / {times['explicit_forward_backward_ms']:.0f} ms"
            " (forward / forward + backward)",
            flush=True,
        )
    return rows


def probe_deconv(config: MWMConfig, repeats: int) -> list[dict]:
    frames, depth = config.batch_size * config.batch_length, config.cnn_depth
    backward = torch.ops.aten.convolution_backward
    rows = []
    for cin, cout, k, size in ((4 * depth, 2 * depth, 5, 5), (2 * depth, depth, 6, 13), (depth, 3, 6, 30)):
        layer = nn.ConvTranspose2d(cin, cout, k, stride=2).requires_grad_(False)
        weight, bias, x = layer.weight, layer.bias, torch.randn(frames, cin, size, size)
        out = F.conv_transpose2d(x, weight, bias, stride=2)
        grad, (height, width) = torch.randn_like(out), out.shape[-2:]
        subpixel = partial(conv_transpose_subpixel, x, layer)  # the decoder's forward, as it runs
        sub, s = subpixel_weight(weight)
        sub_out = F.conv2d(x, sub, bias.repeat_interleave(4), padding=s - 1)
        pad = (0, 2 * sub_out.shape[-1] - width, 0, 2 * sub_out.shape[-2] - height)
        sub_grad = F.pixel_unshuffle(F.pad(grad, pad), 2)
        native = ([cout], [2, 2], [0, 0], [1, 1], True, [0, 0], 1)
        stride1 = ([4 * cout], [1, 1], [s - 1, s - 1], [1, 1], False, [0, 0], 1)
        times = {
            "native_forward_ms": best_ms(partial(F.conv_transpose2d, x, weight, bias, stride=2), repeats),
            "native_input_grad_ms": best_ms(partial(backward, grad, x, weight, *native, [True, False, False]), repeats),
            "native_weight_grad_ms": best_ms(partial(backward, grad, x, weight, *native, [False, True, True]), repeats),
            "subpixel_forward_ms": best_ms(subpixel, repeats),
            "subpixel_input_grad_ms": best_ms(
                partial(backward, sub_grad, x, sub, *stride1, [True, False, False]), repeats
            ),
            "subpixel_weight_grad_ms": best_ms(
                partial(backward, sub_grad, x, sub, *stride1, [False, True, True]), repeats
            ),
        }
        difference = (subpixel() - out).abs().max().item()
        row = {"layer": f"{cin}->{cout} k{k} {size}->{height}", **times, "max_abs_difference": difference}
        rows.append(row)
        print(f"{row['layer']}: " + "  ".join(f"{n[:-3]} {v:.0f}" for n, v in times.items()) + " ms", flush=True)
    return rows


def _build(algo: str, preset: str, compile: bool = False):
    """An fp32 agent on CPU with the throughput benchmark's synthetic replay (20 episodes of 200 steps)."""
    args = argparse.Namespace(
        preset=preset,
        device="cpu",
        episodes=20,
        episode_length=200,
        no_tune_malloc=False,
        compile=compile,
        compile_mode="default",
    )
    return throughput.build(algo, "none", args)


def probe_variants(preset: str, rounds: int) -> dict:
    """Interleaved MWM iterations: eager, eager with denormals flushed, compiled; and chunked feature passes."""

    eager, compiled = _build("mwm", preset), _build("mwm", preset, compile=True)
    start = time.perf_counter()
    compiled._train_iteration(defaultdict(float))
    compile_seconds = time.perf_counter() - start
    for model in (eager, compiled, eager, compiled):
        model._train_iteration(defaultdict(float))
    seconds = defaultdict(list)
    for _ in range(rounds):
        for name, model, flush in (
            ("eager", eager, False),
            ("flush_denormal", eager, True),
            ("compiled", compiled, False),
        ):
            torch.set_flush_denormal(flush)
            start = time.perf_counter()
            model._train_iteration(defaultdict(float))
            seconds[name].append(time.perf_counter() - start)
        torch.set_flush_denormal(False)
        print({name: round(values[-1], 2) for name, values in seconds.items()}, flush=True)
    autoencoder = eager.policy.autoencoder
    frames = torch.randint(0, 256, (eager.config.batch_size * eager.config.batch_length, 3, 64, 64), dtype=torch.uint8)
    whole = autoencoder.features(frames)
    chunks = defaultdict(list)
    for _ in range(rounds):
        for size in (len(frames), len(frames) // 4, len(frames) // 16):
            start = time.perf_counter()
            out = torch.cat([autoencoder.features(frames[i : i + size]) for i in range(0, len(frames), size)])
            chunks[size].append(time.perf_counter() - start)
            if not torch.equal(out, whole):
                raise AssertionError(f"the feature pass in chunks of {size} frames changed its values")
    result = {
        "iteration_seconds_median": {name: statistics.median(values) for name, values in seconds.items()},
        "iteration_seconds": dict(seconds),
        "first_compiled_iteration_seconds": compile_seconds,
        "feature_pass_seconds_median": {str(size): statistics.median(values) for size, values in chunks.items()},
    }
    print(json.dumps({k: result[k] for k in ("iteration_seconds_median", "feature_pass_seconds_median")}, indent=1))
    return result


def probe_decoder(preset: str, rounds: int) -> dict:
    """Interleaved DreamerV2 iterations (and the decoder alone) with and without the sub-pixel forward."""

    model = _build("dreamerv2", preset)
    decoder, config = model.policy.world_model.decoder, model.config
    feature = torch.randn(config.batch_size * config.batch_length, config.feature_size)
    target = torch.rand(len(feature), 3, 64, 64) - 0.5
    for _ in range(2):
        model._train_iteration(defaultdict(float))
    seconds, decoder_seconds = defaultdict(list), defaultdict(list)
    for round_ in range(rounds):
        for subpixel in (True, False) if round_ % 2 == 0 else (False, True):
            name = "subpixel" if subpixel else "transposed"
            decoder.subpixel_forward = subpixel
            start = time.perf_counter()
            model._train_iteration(defaultdict(float))
            seconds[name].append(time.perf_counter() - start)
            decoder.zero_grad()
            start = time.perf_counter()
            decoder.loss(feature, target).mean().backward()
            decoder_seconds[name].append(time.perf_counter() - start)
        print({name: round(values[-1], 2) for name, values in seconds.items()}, flush=True)
    decoder.subpixel_forward = True
    result = {
        "iteration_seconds_median": {name: statistics.median(values) for name, values in seconds.items()},
        "decoder_seconds_median": {name: statistics.median(values) for name, values in decoder_seconds.items()},
        "iteration_seconds": dict(seconds),
        "decoder_seconds": dict(decoder_seconds),
        "rounds_faster_with_subpixel": sum(a < b for a, b in zip(seconds["subpixel"], seconds["transposed"])),
    }
    print(json.dumps({k: result[k] for k in ("iteration_seconds_median", "decoder_seconds_median")}, indent=1))
    return result


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="small")
    parser.add_argument("--probes", nargs="+", choices=PROBES, default=list(PROBES))
    parser.add_argument("--repeats", type=int, default=5, help="timings per kernel (the best is kept)")
    parser.add_argument("--rounds", type=int, default=6, help="interleaved rounds of the variants")
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    tune_cpu_malloc()
    config = get_config(args.preset)
    report: dict = {"threads": torch.get_num_threads()}
    if "gemm" in args.probes:
        report["gemm_gflops"] = probe_gemm(config, args.repeats)
    if "attention" in args.probes:
        report["attention"] = probe_attention(config, args.repeats)
    if "deconv" in args.probes:
        report["deconv"] = probe_deconv(config, args.repeats)
    if "variants" in args.probes:
        report["variants"] = probe_variants(args.preset, args.rounds)
    if "decoder" in args.probes:
        report["decoder"] = probe_decoder(args.preset, args.rounds)
    report.update(environment_record("cpu", args.preset, "none"))
    report["command"] = command_line("benchmarks/probes/cpu_probes.py", argv)
    throughput.write_report(args.json, report)


if __name__ == "__main__":
    main()
