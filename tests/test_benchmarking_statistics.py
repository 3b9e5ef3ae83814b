"""Aggregate statistics: rliable's estimators, the exact paired test, power."""

import json
import sys

import pytest

from tests.benchmark_helpers import ROOT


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
