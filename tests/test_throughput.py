"""benchmarks/throughput.py and the CPU probes: warm-up, tables, FLOP counts."""

import json

import pytest
import torch

from tests.benchmark_helpers import ROOT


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
    # A 50K-env-step run (the default): (25 000 - 500 random steps) / 2 iterations, and MWM's 100 AE-only
    # updates (tiny) or DreamerV2's pretraining updates.
    mwm, dreamerv2 = report["mwm"], report["dreamerv2"]
    assert mwm["run_env_steps"] == 50_000
    assert mwm["update_hours_of_a_run"] == pytest.approx((12_250 * mwm["iteration_ms"] + 100 * mwm["ae_ms"]) / 3.6e6)
    assert dreamerv2["update_hours_of_a_run"] >= 12_250 * dreamerv2["iteration_ms"] / 3.6e6
    for algo in ("mwm", "dreamerv2"):
        assert 1 <= report[algo]["warmup_iterations"] <= 10 and report[algo]["minor_faults_per_iteration"] >= 0
        assert report[algo]["iteration_ms"] == report[algo]["iteration_ms_per_round"][0]
    assert report["mwm"]["tflop_per_iteration"] > report["dreamerv2"]["tflop_per_iteration"] * 0.5
    assert report["mwm_over_dreamerv2"] > 0 and "torch" in report["versions"] and report["matmul_gflops"] > 0
    assert "MWM / DreamerV2 iteration time" in capsys.readouterr().out


def test_throughput_times_an_ablation_variant_beside_its_algorithm(throughput, tmp_path):
    out = tmp_path / "throughput.json"
    throughput.main(
        ["--algos", "mwm", "mwm-ae-batch-x4", "--preset", "tiny", "--iterations", "1", "--episodes", "2"]
        + ["--episode-length", "40", "--ceiling-size", "256", "--json", str(out)]
    )
    report = json.loads(out.read_text())
    assert set(report) >= {"mwm", "mwm-ae-batch-x4"} and "mwm_over_dreamerv2" not in report
    # Four times the AE's frames an update: more of the AE's products, the world model's unchanged.
    flops = {name: report[name]["tflop_per_iteration"] for name in ("mwm", "mwm-ae-batch-x4")}
    assert flops["mwm-ae-batch-x4"] > 1.2 * flops["mwm"]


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
