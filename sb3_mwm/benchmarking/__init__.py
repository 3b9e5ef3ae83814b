"""Machinery of the benchmarks: resumable runs, local or Ray launchers, the paper's metric, summaries.

Used by ``benchmarks/metaworld50.py``, ``benchmarks/dmc.py`` and ``benchmarks/ablations.py``. A run is one
(task, seed): it trains, evaluates every ``eval_every`` env steps, checkpoints the model and its replay, and
writes its evaluation points in the schema of the authors' reference file, so that a killed run resumes
from its last checkpoint and a finished one is skipped. One module a job:

- ``reference``: the paper's metric on the authors' curves (per-task scores, the headline table);
- ``records``: provenance stored with every result, result files and training logs;
- ``protocol``: paired evaluation episodes, the training env's seeds, one evaluation;
- ``specs``: run specs and the benchmark scripts' shared arguments;
- ``runner``: one resumable run, its lock and its checkpoints;
- ``launchers``: many runs in local worker processes or as Ray tasks, with a status line;
- ``statistics``: IQM, mean and probability of improvement with stratified bootstrap CIs, and power;
- ``plots``: learning curves over the paper's, and the aggregate's;
- ``summaries``: the tables, aggregates and plots of finished runs, written to their folder.
"""

from sb3_mwm.benchmarking.launchers import (
    run_all,
    run_and_summarize,
)
from sb3_mwm.benchmarking.plots import (
    plot_aggregate,
    plot_curves,
)
from sb3_mwm.benchmarking.protocol import (
    EVAL_PROTOCOLS,
    EVAL_SEED_BASE,
    EVAL_SEED_STRIDE,
    eval_episode_seeds,
    resume_env_seed,
    train_env_seed,
)
from sb3_mwm.benchmarking.records import (
    collect_runs,
    command_line,
    environment_record,
    git_state,
    provenance,
    read_result,
    training_log,
    write_record,
)
from sb3_mwm.benchmarking.reference import (
    FINAL_POINTS,
    REFERENCE_FILE,
    budget_groups,
    clip_reference,
    final_score,
    headline,
    key_task,
    load_reference,
    per_task_scores,
    task_key,
    task_last_steps,
)
from sb3_mwm.benchmarking.runner import (
    RunLocked,
    run_lock,
    run_one,
)
from sb3_mwm.benchmarking.specs import (
    RunSpec,
    add_metaworld_arguments,
    add_run_arguments,
    algorithm_class,
    algorithm_policy,
    check_overrides,
    dmc_specs,
    metaworld_run_fields,
    metaworld_specs,
)
from sb3_mwm.benchmarking.statistics import (
    AGGREGATE_REPS,
    aggregate,
    aggregate_statement,
    aggregate_table,
    iqm,
    paired_permutation_test,
    paired_scores,
    paper_aggregate,
    probability_of_improvement,
    score_matrices,
    stratified_resamples,
    subsample_power,
)
from sb3_mwm.benchmarking.summaries import (
    aggregated_runs,
    points_table,
    summarize,
    write_aggregate,
)

__all__ = [
    "provenance",
    "write_record",
    "paired_permutation_test",
    "paired_scores",
    "dmc_specs",
    "run_and_summarize",
    "REFERENCE_FILE",
    "FINAL_POINTS",
    "load_reference",
    "task_key",
    "key_task",
    "final_score",
    "per_task_scores",
    "budget_groups",
    "headline",
    "task_last_steps",
    "clip_reference",
    "environment_record",
    "git_state",
    "command_line",
    "read_result",
    "training_log",
    "collect_runs",
    "EVAL_PROTOCOLS",
    "EVAL_SEED_BASE",
    "EVAL_SEED_STRIDE",
    "eval_episode_seeds",
    "resume_env_seed",
    "train_env_seed",
    "RunSpec",
    "algorithm_class",
    "algorithm_policy",
    "check_overrides",
    "metaworld_specs",
    "add_run_arguments",
    "add_metaworld_arguments",
    "metaworld_run_fields",
    "RunLocked",
    "run_lock",
    "run_one",
    "run_all",
    "AGGREGATE_REPS",
    "score_matrices",
    "iqm",
    "probability_of_improvement",
    "stratified_resamples",
    "aggregate",
    "paper_aggregate",
    "subsample_power",
    "aggregate_table",
    "aggregate_statement",
    "plot_curves",
    "plot_aggregate",
    "summarize",
    "points_table",
    "aggregated_runs",
    "write_aggregate",
]
