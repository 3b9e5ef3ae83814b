#!/usr/bin/env bash
# Rebuild the fair comparison's run folder on a new machine from the committed records, so that the queues
# (benchmarks/fair_cpu.sh) skip the runs that finished and start the others:
#
#   bash benchmarks/fair_cpu_restore.sh ~/fair [~/fair_code COMMIT]
#
# Copies result.json and training_log.csv of every *finished* run in benchmarks/results/fair_cpu/runs/ into
# OUT/runs/<run>/ where OUT has no record of it yet (a record of a run in progress is left out: with no
# checkpoint the run starts over, and its old record would only be overwritten). With a worktree path and a
# commit, also makes that detached git worktree (the code the queues import) if it is not there. RECORDS
# (default: benchmarks/results/fair_cpu/runs) is the folder the records are read from.
set -euo pipefail
out=${1:?output folder, e.g. ~/fair}
repo=$(cd "$(dirname "$0")/.." && pwd)
if [ $# -ge 3 ] && [ ! -d "$2" ]; then
  git -C "$repo" worktree prune
  git -C "$repo" worktree add --detach "$2" "$3"
fi
mkdir -p "$out/runs"
python3 - "${RECORDS:-$repo/benchmarks/results/fair_cpu/runs}" "$out/runs" <<'PY'
import json, pathlib, shutil, sys

source, target = map(pathlib.Path, sys.argv[1:])
for record in sorted(source.glob("*/result.json")):
    run = record.parent.name
    if not json.loads(record.read_text()).get("finished"):
        print(f"{run}: in progress when committed, left out (it starts over)")
    elif (target / run / "result.json").exists():
        print(f"{run}: already in {target}")
    else:
        (target / run).mkdir(parents=True, exist_ok=True)
        for name in ("result.json", "training_log.csv"):
            if (record.parent / name).exists():
                shutil.copy2(record.parent / name, target / run / name)
        print(f"{run}: finished, record copied")
PY
