#!/usr/bin/env bash
# The fair comparison's runs (MWM small against the like-for-like DreamerV2 small), resumable: one queue per
# core with one torch thread, seed by seed over the tasks, 50K env steps, 10 episodes every 10K. A killed
# queue restarted with the same OUT resumes each run from its last checkpoint (taken at every evaluation point
# and at every piece of 250 policy steps between them, ~5 minutes of a `small` run on one fp32 core: a
# machine's shutdown loses at most that; a checkpoint takes ~1 s).
#
# With the project's venv active (. .venv/bin/activate), one queue per method:
#   nohup bash benchmarks/fair_cpu.sh mwm 0 ~/fair > fair_mwm.log 2>&1 &
#   nohup bash benchmarks/fair_cpu.sh dreamerv2 1 ~/fair > fair_dreamerv2.log 2>&1 &
# or two queues over both methods (`both`), which keep both cores busy to the last run: each takes the next
# run that no other queue holds (a lock per run, `queue.lock` in its folder; the runner's own `run.lock`
# refuses a second process on a run in any case), runs already started first, then (task, seed) by
# (task, seed), MWM and DreamerV2 of one pair next to each other:
#   nohup bash benchmarks/fair_cpu.sh both 0 ~/fair > fair_0.log 2>&1 &
#   sleep 5; nohup bash benchmarks/fair_cpu.sh both 1 ~/fair > fair_1.log 2>&1 &
# or one queue on both cores with two torch threads (THREADS=2): each run takes ~0.74 of the time (the
# `small` MWM on a 2-core Zen 3, 2026-12-22: ~0.62 s a policy step against ~0.84 with a second run on the
# other core) for ~0.68 of the two queues' throughput, so each run finishes sooner:
#   THREADS=2 nohup bash benchmarks/fair_cpu.sh both 0-1 ~/fair > fair_01.log 2>&1 &
# then
#   python benchmarks/metaworld50.py --summary-only --out ~/fair   # summary.md, aggregate.md, plots
#
# Keep OUT outside the work tree (checkpoints and replays are GBs); copy result.json and training_log.csv into
# benchmarks/results/fair_cpu/runs/ and run --summary-only there. CODE (default: this checkout) is imported
# through PYTHONPATH: point it at a git worktree of one commit so a long queue never picks up edits.
set -u
algo=${1:?mwm, dreamerv2 or both}; core=${2:?a CPU core or cores (taskset -c)}; out=${3:?output folder}
threads=${THREADS:-1}
case "$threads" in
  '' | *[!0-9]* | 0) echo "fair_cpu.sh: THREADS is a number of torch threads (1 or more), got '$threads'" >&2; exit 2 ;;
esac
case "$algo" in
  mwm | dreamerv2) algos=("$algo") ;;
  both) algos=(mwm dreamerv2) ;;
  *) echo "fair_cpu.sh: the first argument is mwm, dreamerv2 or both, got '$algo'" >&2; exit 2 ;;
esac
code=${CODE:-$(cd "$(dirname "$0")/.." && pwd)}
# BUDGET_SCALE=0.2 resumes every finished run (kept with its replay) to 100K env steps: the comparison's rule when
# the aggregate CIs overlap at 50K. A finished run without its replay (or with only its record, restored by
# benchmarks/fair_cpu_restore.sh on a new machine) stops the queue with an error: move its folder away to run
# it again from the start.
scale=${BUDGET_SCALE:-0.1}
cd "$code"
export PYTHONPATH="$code" MUJOCO_GL=egl OMP_NUM_THREADS=$threads
# Seed by seed across the four separating tasks (one seed of each gives the first stratified aggregate),
# then window-close; each run resumes from its checkpoint where it has one.
run() {  # algo, task, seed
  local name="$1_metaworld_${2//-/_}_seed$3" rc
  mkdir -p "$out/runs/$name"
  flock -n -E 75 "$out/runs/$name/queue.lock" taskset -c "$core" python benchmarks/metaworld50.py --algo "$1" \
    --preset small --tasks "$2" --seeds "$3" \
    --budget-scale "$scale" --eval-every 10000 --fast-render --threads "$threads" --workers 1 --checkpoint-every 1 \
    --checkpoint-minutes 4 --keep-replay \
    --poll 300 --out "$out"
  rc=$?
  if [ "$rc" -eq 75 ]; then echo "$name: another queue holds it; next" && return 0; fi
  [ "$rc" -eq 0 ] || exit 1
}
queue=()
for seed in 0 1 2; do
  for task in plate-slide-back button-press-wall plate-slide-side window-open; do
    for a in "${algos[@]}"; do queue+=("$a $task $seed"); done
  done
done
for seed in 0 1 2; do for a in "${algos[@]}"; do queue+=("$a window-close $seed"); done; done
# Runs already started (a checkpoint, a record not finished) first, so that no checkpoint waits for a new run.
for entry in "${queue[@]}"; do
  read -r a task seed <<< "$entry"
  folder="$out/runs/${a}_metaworld_${task//-/_}_seed$seed"
  if [ -f "$folder/checkpoint.zip" ] && grep -q '"finished": false' "$folder/result.json" 2> /dev/null; then
    run "$a" "$task" "$seed"
  fi
done
for entry in "${queue[@]}"; do
  read -r a task seed <<< "$entry"
  run "$a" "$task" "$seed"
done
