"""What each run's policy collected while it trained: reward a step of its training episodes, stretch by stretch.

    python benchmarks/training_rewards.py RUN [RUN ...] --out FILE.md [--every 5000]

RUN is a benchmark run folder: a committed one under ``benchmarks/results/<benchmark>/runs/`` (its
``training_log.csv``) or a run's own (its ``logs/segment*/progress.csv``, merged); no checkpoint or
replay is needed. For each stretch of ``--every`` policy steps: the reward a step of the training
episodes that ended in it (from SB3's running episode means,
:func:`sb3_mwm.diagnostics.training_reward_stretches`; the first stretches are the random prefill) and,
at its end, the actor's imagined reward a step in reward units (its imagination starts from states
spread over the whole replay, so it trails what the newest episodes collect). Two methods run with the
same seed share their prefill, so their first stretches of training compare like with like. A second
table gives each run's world-model loss terms over its last stretch
(:func:`sb3_mwm.diagnostics.world_model_loss_terms`): reconstruction, reward, KL and the reward term's
size against the reconstruction's. Writes FILE.md and FILE.json beside it (with the command, versions
and commit).
"""

from __future__ import annotations

import argparse
import csv
import pathlib

from sb3_mwm.benchmarking import provenance, training_log, write_record
from sb3_mwm.diagnostics import training_reward_stretches, world_model_loss_terms


def number(value: float | None, digits: int) -> str:
    """A table cell: ``value`` to ``digits`` decimals, or a dash where there is none."""
    return "–" if value is None else f"{value:.{digits}f}"


def span(start: int, end: int) -> str:
    """A stretch of policy steps as the tables head it, e.g. ``20-25K``."""
    return f"{start // 1000}-{end // 1000}K"


def table(runs: dict[str, list[dict]], every: int) -> list[str]:
    """Markdown rows, one per run: reward a step collected in each stretch of ``every`` policy steps, then
    imagined at each end."""
    ends = sorted({entry["end"] for stretches in runs.values() for entry in stretches})

    def cell(stretches: list[dict], end: int, key: str) -> str:
        return number(next((entry[key] for entry in stretches if entry["end"] == end), None), 1)

    spans = [span(end - every, end) for end in ends]
    at = " / ".join(f"{end // 1000}K" for end in ends)
    head = f"| run | collected a step, {' / '.join(spans)} | imagined a step at {at} |"
    lines = [head, "|---|---|---|"]
    for name, stretches in runs.items():
        collected = " / ".join(cell(stretches, end, "reward_per_step") for end in ends)
        imagined = " / ".join(cell(stretches, end, "imagined_reward") for end in ends)
        lines.append(f"| {name} | {collected} | {imagined} |")
    return lines


def loss_table(losses: dict[str, dict]) -> list[str]:
    """Markdown rows, one per run: its world-model loss terms over its last stretch."""
    lines = [
        "| run | policy steps | reconstruction | reward | KL | reward / reconstruction |",
        "|---|---|---|---|---|---|",
    ]
    for name, terms in losses.items():
        values = [number(terms["reconstruction"], 2), number(terms["reward"], 3), number(terms["kl"], 2)]
        share = number(terms["reward_share"], 4)
        lines.append(f"| {name} | {span(terms['start'], terms['end'])} | {' | '.join(values)} | {share} |")
    return lines


def main(argv=None) -> dict[str, list[dict]]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", help="run folders (training_log.csv or logs/segment*/progress.csv)")
    parser.add_argument("--out", required=True, help="markdown table to write (and .json beside it)")
    parser.add_argument("--every", type=int, default=5000, help="policy steps a stretch")
    args = parser.parse_args(argv)
    started_from = provenance("benchmarks/training_rewards.py", argv)
    runs, losses = {}, {}
    for folder in map(pathlib.Path, args.runs):
        log = folder / "training_log.csv"
        if log.exists():
            with log.open(newline="") as file:
                rows = list(csv.DictReader(file))
        elif any(folder.glob("logs/segment*/progress.csv")):
            rows = training_log(folder)[1]
        else:
            raise SystemExit(f"{folder} has neither training_log.csv nor logs/segment*/progress.csv")
        try:
            runs[folder.name] = training_reward_stretches(rows, args.every)
        except ValueError as error:
            raise SystemExit(f"{folder}: {error}") from error
        end = max((entry["end"] for entry in runs[folder.name]), default=args.every)
        losses[folder.name] = {
            "start": end - args.every,
            "end": end,
            **world_model_loss_terms(rows, end - args.every, end),
        }
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    lines = table(runs, args.every)
    lines += ["", "World-model loss terms over each run's last stretch (logged values, before their weights):", ""]
    lines += loss_table(losses)
    out.write_text("\n".join(lines) + "\n")
    write_record(out.with_suffix(".json"), {**started_from, "runs": runs, "losses": losses})
    print("\n".join(lines))
    print(f"Wrote {out} and {out.with_suffix('.json')}")
    return runs


if __name__ == "__main__":
    main()
