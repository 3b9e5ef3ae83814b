#!/usr/bin/env bash
# Time the README's Quickstart command 1 as a newcomer runs it: pasted whole into a fresh clone of this
# repository's HEAD, with a clean HOME, under a pseudo-terminal (`script`) so that the progress bar draws.
# Run it on a quiet machine (it trains for ~40 minutes on a 2-core AMX CPU):
#   bash benchmarks/time_quickstart.sh [work folder, default a new temporary folder]
# It prints the exit code and seconds; the transcript is <work folder>/typescript.
set -u
repo=$(cd "$(dirname "$0")/.." && pwd)
work=${1:-$(mktemp -d)}
rm -rf "$work" && mkdir -p "$work/home"
git clone -q "$repo" "$work/clone" && cd "$work/clone" && git log --oneline -1
export HOME=$work/home
unset VIRTUAL_ENV
PATH=$(echo "$PATH" | tr ':' '\n' | grep -v "^$repo/.venv" | paste -sd:)
python3 -c 'import re; quickstart = open("README.md").read().split("## Quickstart")[1]; print(re.findall(r"```bash\n(.*?)\n```", quickstart, re.S)[0])' > "$work/command.sh"
echo "command: $(cat "$work/command.sh")"
start=$(date +%s)
echo "start $(date -u +%FT%TZ)"
script -q -e -c "bash $work/command.sh" "$work/typescript" > /dev/null
rc=$?
echo "exit code $rc in $(($(date +%s) - start)) s, end $(date -u +%FT%TZ)"
sed 's/\x1b\[[0-9;?]*[a-zA-Z]//g' "$work/typescript" | tr '\r' '\n' | grep -a -E "^(Trained in|Evaluation over)"
exit $rc
