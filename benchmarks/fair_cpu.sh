#!/usr/bin/env bash
# The fair comparison's runs (MWM small against the like-for-like DreamerV2 small), resumable: one queue per
# algorithm, pinned to one core with one torch thread, seed by seed over the tasks, 50K env steps, 10
# episodes every 10K. A killed queue restarted with the same OUT resumes each run from its last checkpoint (taken at
# every evaluation point and at every piece of 250 policy steps between them, ~5 minutes of a `small` run on one
# fp32 core: a session's end loses at most that; a checkpoint takes ~1 s).
#
# With the project's venv active (. .venv/bin/activate):
#   nohup bash benchmarks/fair_cpu.sh mwm 0 /work/runs/fair > fair_mwm.log 2>&1 &
#   nohup bash benchmarks/fair_cpu.sh dreamerv2 1 /work/runs/fair > fair_dreamerv2.log 2>&1 &
#   python benchmarks/metaworld50.py --summary-only --out /work/runs/fair   # summary.md, aggregate.md, plots
#
# Keep OUT outside the work tree (checkpoints and replays are GBs); copy result.json and training_log.csv into
# benchmarks/results/fair_cpu/runs/ and run --summary-only there. CODE (default: this checkout) is imported
# through PYTHONPATH: point it at a git worktree of one commit so a long queue never picks up edits.
set -u
algo=${1:?mwm or dreamerv2}; core=${2:?a CPU core}; out=${3:?output folder}
code=${CODE:-$(cd "$(dirname "$0")/.." && pwd)}
# BUDGET_SCALE=0.2 resumes every finished run (kept with its replay) to 100K env steps: the issue's rule when
# the aggregate CIs overlap at 50K. A finished run without its replay (or with only its record, restored by
# benchmarks/fair_cpu_restore.sh on a new machine) stops the queue with an error: move its folder away to run
# it again from the start.
scale=${BUDGET_SCALE:-0.1}
cd "$code"
export PYTHONPATH="$code" MUJOCO_GL=egl OMP_NUM_THREADS=1
# Seed by seed across the four separating tasks (one seed of each gives the first stratified aggregate),
# then window-close. A run already started (plate-slide-back seed 0) resumes where it stopped.
run() {  # task, seed
  taskset -c "$core" python benchmarks/metaworld50.py --algo "$algo" --preset small --tasks "$1" --seeds "$2" \
    --budget-scale "$scale" --eval-every 10000 --fast-render --threads 1 --workers 1 --checkpoint-every 1 \
    --checkpoint-minutes 4 --keep-replay \
    --poll 300 --out "$out" || exit 1
}
for seed in 0 1 2; do
  for task in plate-slide-back button-press-wall plate-slide-side window-open; do run "$task" "$seed"; done
done
for seed in 0 1 2; do run window-close "$seed"; done
