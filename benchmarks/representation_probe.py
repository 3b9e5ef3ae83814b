"""What a world model can learn from a representation: MWM's AE tokens against DreamerV2's pixels, on a fixed replay.

    python benchmarks/representation_probe.py --tasks door-lock reach --variants mwm dreamerv2 --amp none bf16
    python benchmarks/representation_probe.py --tasks door-lock --variants mwm-paper-ratios --ae-updates 4000
    python benchmarks/representation_probe.py --tasks door-lock --variants mwm-ae-192x2 -c ae_batch_size=256
    python benchmarks/representation_probe.py --tasks door-lock --replay-kwarg episodes_per_level=0   # prefill only
    python benchmarks/representation_probe.py --table-only     # probe.md from the records in --out

For each task, a replay is recorded once and cached (``$SB3_MWM_CACHE``, default ``~/.cache/sb3_mwm``): the
runs' 5 000-step random prefill plus episodes of Meta-World's scripted policy at four action-noise levels,
and held-out episodes of the same kinds. For each variant (``benchmarks/ablations.py``'s names) and
precision, MWM's AE trains alone for its AE-only budget, then a fresh world model trains for
``--wm-updates`` on its tokens, with the AE frozen and with it training on; DreamerV2's world model trains
as many updates on the pixels. ``-c KEY=VALUE`` changes a config field on top of the variant's, and the row
is named after both (``mwm-ae-192x2+ae_batch_size=256``; ``+ae-updates=4000`` where ``--ae-updates`` changes
an AE's budget). ``--replay-kwarg episodes_per_level=0`` trains on the random prefill alone (the held-out
episodes keep the scripted ones); ``episodes_per_level=15`` gives the world model three times the scripted
episodes (replay ``mixed-15``). Each configuration writes ``records/<task>_<replay>_<row>_<amp>.json``
(command, config, CPU, commit, the replay's episodes, every measurement) and is skipped when its record
exists; ``probe.md`` is the table of every record, ``probe.png`` its KL curves. See :mod:`sb3_mwm.probe` for the
measures.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import pathlib
import re
import statistics
import sys

import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))  # ablations.py, beside this script

from ablations import VARIANTS, variant_overrides  # noqa: E402

from sb3_mwm import ALGORITHMS  # noqa: E402
from sb3_mwm.benchmarking import command_line, environment_record, write_record  # noqa: E402
from sb3_mwm.common.config import get_config, parse_overrides  # noqa: E402
from sb3_mwm.common.precision import resolve_amp  # noqa: E402
from sb3_mwm.probe import (  # noqa: E402
    OPEN_LOOP_STEPS,
    ProbeReplaySpec,
    build_probe_replay,
    run_probe,
    summarize_probe,
)

SCREENING_TASKS = ("button-press-topdown", "door-lock", "reach", "drawer-open")
"""The tasks the ``small`` preset is chosen on (none of the fair comparison's five)."""


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["door-lock", "reach"])
    parser.add_argument("--variants", nargs="+", default=["mwm", "dreamerv2"], choices=sorted(VARIANTS))
    parser.add_argument("--preset", default="small")
    parser.add_argument("--amp", nargs="+", default=["none"], choices=["none", "bf16"], help="precisions to probe")
    parser.add_argument("--ae-updates", type=int, default=None, help="AE-only updates (default: the config's)")
    parser.add_argument(
        "-c",
        "--config",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a config field on top of each variant's (the row is named after it)",
    )
    parser.add_argument("--wm-updates", type=int, default=1500)
    parser.add_argument("--log-every", type=int, default=100)
    parser.add_argument("--modes", nargs="+", default=["frozen", "training"], choices=["frozen", "training"])
    parser.add_argument("--settle", type=int, default=300, help="the table's KL is averaged after this many updates")
    parser.add_argument("--seed", type=int, default=0, help="the replay's and the models' seed")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--cache", default=None, help="folder of the cached replays")
    parser.add_argument(
        "--replay-kwarg", action="append", default=[], metavar="KEY=VALUE", help="a ProbeReplaySpec field"
    )
    parser.add_argument("--out", default="benchmarks/results/representation_probe")
    parser.add_argument("--table-only", action="store_true", help="write probe.md from the records; no training")
    return parser.parse_args(argv)


def replay_spec(task: str, seed: int, pairs: list[str]) -> ProbeReplaySpec:
    """The replay of ``task`` with ``--replay-kwarg`` fields."""
    fields = parse_overrides(pairs)
    if "noise_levels" in fields:
        fields["noise_levels"] = tuple(fields["noise_levels"])
    try:
        return ProbeReplaySpec(task=task, seed=seed, **fields)
    except TypeError as error:
        raise SystemExit(f"--replay-kwarg: {error}") from error


def replay_kind(spec: ProbeReplaySpec) -> str:
    """``"mixed"``: the random prefill and the scripted policy's episodes (``"mixed-15"`` with 15 a noise level
    instead of the default's); ``"random"``: the prefill alone (the data a run's world model starts on); with
    ``-heldout<seed>`` where the held-out episodes have their own seed, and ``-seed<seed>`` where the replay's
    (and the models') seed is not 0."""
    defaults = ProbeReplaySpec  # the fields' defaults
    if not (spec.episodes_per_level and spec.noise_levels):
        kind = "random"
    else:
        per_level = spec.episodes_per_level
        kind = "mixed" if per_level == defaults.episodes_per_level else f"mixed-{per_level}"
    if spec.heldout_seed is not None:
        kind = f"{kind}-heldout{spec.heldout_seed}"
    return kind if spec.seed == defaults.seed else f"{kind}-seed{spec.seed}"


def row_name(variant: str, config: dict, ae_updates: int | None = None) -> str:
    """The row's name: the variant, then each ``--config`` field, then ``--ae-updates`` where it changed an AE's
    budget (``ae_updates``: None otherwise)."""
    parts = [variant, *(f"{key}={value}" for key, value in config.items())]
    if ae_updates is not None:
        parts.append(f"ae-updates={ae_updates}")
    return "+".join(parts).replace(" ", "")


def _cell(value, digits: int = 2) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def cpu_labels(records: list[dict]) -> dict[str, str]:
    """A letter for each CPU the records ran on (A, B, ...), in sorted order of the CPUs' names."""
    models = sorted({record["environment"]["cpu_model"] for record in records})
    return {model: chr(ord("A") + index) for index, model in enumerate(models)}


def table(records: list[dict]) -> str:
    """The markdown table of every record, a row per (task, variant, precision, mode, commit), below the CPUs'
    legend: the seconds an update took carry their CPU's letter (``cpu_labels``); the last column is the commit
    of the code that ran."""
    labels = cpu_labels(records)
    lines = [
        "CPUs: " + "; ".join(f"{label}: {model}" for model, label in labels.items()) + ".",
        "",
        "| task | replay | variant | precision | world model on | token variance at start | KL after settling (min) | "
        "target explained | reward R² filtering | open loop "
        + " / ".join(map(str, OPEN_LOOP_STEPS))
        + " | reward R², trained-on episodes | linear readout R²: embedding / latent | AE reward head R² "
        "| s / update (CPU) | commit |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    order = lambda r: (r["task"], r.get("replay_kind", "mixed"), r["variant"], r["amp"], r["environment"]["git_commit"])  # noqa: E731
    for record in sorted(records, key=order):
        for mode, row in record["summary"].items():
            loop = " / ".join(_cell(row[f"reward_r2_open_loop_{h}"]) for h in OPEN_LOOP_STEPS)
            kl = f"{row['kl_after_settle']:.2f} ({row['kl_min_after_settle']:.2f})"
            lines.append(
                f"| {record['task']} | {record.get('replay_kind', 'mixed')} | {record['variant']} | {record['amp']} | "
                f"{mode} | "
                f"{_cell(row['token_variance_start'], 3)} | {kl} | "
                f"{row['explained']:.2f} | {row['reward_r2']:.2f} | {loop} | {_cell(row.get('reward_r2_trained'))} | "
                f"{_cell(row.get('readout_r2_embedding'))} / {_cell(row.get('readout_r2_latent'))} | "
                f"{_cell(row.get('ae_reward_r2'))} | {row['seconds_per_wm_update']:.2f} "
                f"({labels[record['environment']['cpu_model']]}) | {record['environment']['git_commit'][:7]} |"
            )
    return "\n".join(lines)


def runs_current_config(record: dict) -> bool:
    """Whether the record's resolved config is what its algorithm, preset and overrides resolve to in this code: a
    record made before a default changed (or a field was added or removed) is not."""
    preset = record["preset"]
    defaults = ALGORITHMS[record["algo"]].preset_defaults(preset)
    try:
        now = dataclasses.asdict(get_config(preset, **{**defaults, **record["overrides"]}))
    except (TypeError, ValueError):
        return False
    return json.loads(json.dumps(now)) == record["result"]["config"]  # tuples as JSON lists


def replay_over_draws(record: dict) -> str:
    """The record's replay name without its ``--seed`` (``mixed-heldout1-seed1`` -> ``mixed-heldout1``)."""
    return re.sub(r"-seed\d+$", "", record.get("replay_kind", "mixed"))


def draws_table(records: list[dict]) -> str:
    """The rows of this code's configs (:func:`runs_current_config`) over their draws: one line per task, replay
    (its seed left out), row, precision and mode, with the held-out reward R² of each ``--seed`` and the means."""
    groups: dict[tuple, list[dict]] = {}
    for record in records:
        if not runs_current_config(record):
            continue
        settings = record["settings"]
        replay = replay_over_draws(record)
        for mode, row in record["summary"].items():
            key = (record["task"], replay, record["variant"], record["amp"], mode, settings["ae_updates"])
            key += (settings["wm_updates"], settings["settle"])
            groups.setdefault(key, []).append({**row, "seed": settings["seed"]})
    lines = [
        "| task | replay | row | precision | world model on | reward R² held out, by seed | mean | "
        f"open loop {OPEN_LOOP_STEPS[-1]}, mean | latent readout R², mean | KL, mean | s / update, median |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key, rows in sorted(groups.items()):
        rows = sorted(rows, key=lambda row: row["seed"])
        by_seed = ", ".join(f"{row['seed']}: {row['reward_r2']:.2f}" for row in rows)

        def mean(field: str, rows=rows) -> float | None:
            values = [row[field] for row in rows if row.get(field) is not None]
            return sum(values) / len(values) if values else None

        seconds = statistics.median(row["seconds_per_wm_update"] for row in rows)
        task, replay, variant, amp, mode = key[:5]
        lines.append(
            f"| {task} | {replay} | {variant} | {amp} | {mode} | {by_seed} | {mean('reward_r2'):.2f} | "
            f"{_cell(mean(f'reward_r2_open_loop_{OPEN_LOOP_STEPS[-1]}'))} | {_cell(mean('readout_r2_latent'))} | "
            f"{mean('kl_after_settle'):.2f} | {seconds:.2f} |"
        )
    return "\n".join(lines)


def explained_vs_carrying(records: list[dict]) -> str:
    """Over every record of a task, replay (its seed left out), algorithm and mode with at least 3 rows, whatever
    their variant or code: how the share of the target the world model explains on held-out frames goes with
    the held-out reward R² (Pearson's r over the rows), with each quantity's range; empty where no group has 3."""
    groups: dict[tuple, list[dict]] = {}
    for record in records:
        replay = replay_over_draws(record)
        for mode, row in record["summary"].items():
            groups.setdefault((record["task"], replay, record["algo"], mode), []).append(row)
    lines = [
        "| task | replay | algorithm | world model on | rows | target explained | reward R² held out | Pearson r |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (task, replay, algo, mode), rows in sorted(groups.items()):
        if len(rows) < 3:
            continue
        explained, r2 = [row["explained"] for row in rows], [row["reward_r2"] for row in rows]
        try:
            r = f"{statistics.correlation(explained, r2):.2f}"
        except statistics.StatisticsError:  # one of them constant
            r = "–"
        lines.append(
            f"| {task} | {replay} | {algo} | {mode} | {len(rows)} | {min(explained):.2f} to {max(explained):.2f} | "
            f"{min(r2):.2f} to {max(r2):.2f} | {r} |"
        )
    return "\n".join(lines) if len(lines) > 2 else ""


def _replay_panels(records: list[dict], panel_rows: int, height: float):
    """A figure of one panel per task and replay (``panel_rows`` axes stacked), three panels to a row, the last
    row's empty ones hidden: the figure and, per panel in order, its (task, replay), its records by variant and
    precision, and its axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[tuple[str, str], list[dict]] = {}
    for record in records:
        groups.setdefault((record["task"], record.get("replay_kind", "mixed")), []).append(record)
    columns = min(3, len(groups))
    rows = -(-len(groups) // columns)
    figure, axes = plt.subplots(panel_rows * rows, columns, figsize=(4.2 * columns, height * rows), squeeze=False)
    stacks = []
    for index in range(rows * columns):
        row, column = divmod(index, columns)
        stacks.append([axes[panel_rows * row + k, column] for k in range(panel_rows)])
    for stack in stacks[len(groups) :]:
        for axis in stack:
            axis.set_visible(False)
    panels = [
        (key, sorted(group, key=lambda r: (r["variant"], r["amp"])), stack)
        for (key, group), stack in zip(sorted(groups.items()), stacks)
    ]
    return figure, panels


def _save_figure(figure, path: pathlib.Path) -> None:
    import matplotlib.pyplot as plt

    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def plot_probe(records: list[dict], path: pathlib.Path) -> None:
    """Per task and replay, the KL a step (top) and the share of the target's frame-dependent variance the
    decoder predicts (bottom) over the world-model updates, a line per variant, precision and mode."""
    figure, panels = _replay_panels(records, panel_rows=2, height=5.2)
    import matplotlib

    # One colour per variant and mode in every panel; fp32 dashed, bf16 solid.
    kinds = sorted({(r["variant"], mode) for r in records for mode in r["result"]["world_model"]})
    colours = dict(zip(kinds, itertools.cycle(matplotlib.rcParams["axes.prop_cycle"].by_key()["color"])))
    for (task, replay), group, (top, bottom) in panels:
        for record in group:
            for mode, run in record["result"]["world_model"].items():
                log = [entry for entry in run["log"] if "kl" in entry]
                steps = [entry["updates"] for entry in log]
                style = {"color": colours[record["variant"], mode], "ls": "--" if record["amp"] == "none" else "-"}
                label = f"{record['variant']} {record['amp']} {mode}"
                top.plot(steps, [entry["kl"] for entry in log], label=label, **style)
                bottom.plot(steps, [entry["explained"] for entry in log], **style)
        top.set_title(f"{task}, {replay} replay", fontsize=9)
        top.set_ylabel("KL (nats a step)")
        bottom.set_ylabel("target explained")
        bottom.set_xlabel("world-model updates")
        bottom.set_ylim(-0.1, 1.0)
        top.legend(fontsize=6)
    _save_figure(figure, path)


def plot_ae_start(records: list[dict], path: pathlib.Path) -> bool:
    """Per task and replay, the tokens' variance across frames (log scale) over MWM's autoencoder-only
    updates, a line per row (named by its variant, precision and commit): when the autoencoder starts to
    tell frames apart, against when the world model starts. False (and no figure) without an MWM record."""
    records = [record for record in records if record["result"].get("ae")]
    if not records:
        return False
    figure, panels = _replay_panels(records, panel_rows=1, height=3.2)
    for (task, replay), group, (axis,) in panels:
        for record in group:
            log = record["result"]["ae"]["log"]
            axis.plot(
                [entry["updates"] for entry in log],
                [max(entry["frame_variance"], 1e-4) for entry in log],
                ls="--" if record["amp"] == "none" else "-",
                label=f"{record['variant']} {record['amp']} {record['environment'].get('git_commit', '')[:7]}",
            )
        axis.set_yscale("log")
        axis.set_title(f"{task}, {replay} replay", fontsize=9)
        axis.set_xlabel("autoencoder-only updates")
        axis.set_ylabel("tokens' variance across frames")
        axis.legend(fontsize=6)
    _save_figure(figure, path)
    return True


def write_table(out: pathlib.Path) -> str:
    records = [json.loads(path.read_text()) for path in sorted(out.glob("records/*.json"))]
    if not records:
        raise SystemExit(f"no records/*.json under {out}")
    first = records[0]
    settle = first["settings"]["settle"]
    plot_probe(records, out / "probe.png")
    ae_start_plotted = plot_ae_start(records, out / "probe_ae.png")
    lines = [
        "# Representation probe",
        "",
        f"Preset `{first['preset']}`; each world model {first['settings']['wm_updates']} updates on the same "
        f"replay; KL in nats a step averaged over the logs after {settle} updates; target explained: the share "
        "of the reconstruction target's variance across held-out frames that the decoder predicts while "
        "filtering; reward R² on the held-out episodes (open loop: after 5 observed steps); linear readout: a "
        "ridge regression of the reward on the world model's embedding of a frame or on its posterior "
        "feature, fit on the trained-on episodes and scored on the held-out ones; AE reward head: MWM's AE "
        "predicting the reward from one unmasked held-out frame. Rebuild: "
        "`python benchmarks/representation_probe.py --table-only --out " + str(out) + "`; each row's "
        "command, config, CPU and commit are in `records/`.",
        "",
        table(records),
        "",
        "![KL and target explained over the world-model updates](probe.png)",
        "",
        *(
            [
                "MWM's autoencoder-only start, before the world model's first update (a row's token variance at "
                "start is its last point):",
                "",
                "![The tokens' variance across frames over the autoencoder-only updates](probe_ae.png)",
                "",
            ]
            if ae_start_plotted
            else []
        ),
        "## This code's rows over their draws",
        "",
        "The records whose config is what their variant resolves to in this code (a default changed since "
        "leaves a record out), grouped over `--seed` (each seed draws its own replay, model and batches); the "
        "probe moves by ±0.1-0.25 between processes, so one draw is a hint, not a measurement.",
        "",
        draws_table(records),
        "",
    ]
    pattern = explained_vs_carrying(records)
    if pattern:
        lines += [
            "## Target explained and carrying, over rows",
            "",
            "Every record of a task, replay and algorithm (any variant, any code version, any draw) with at least 3 "
            "rows: a pattern across rows, not a cause (rows differ in more than the target explained).",
            "",
            pattern,
            "",
        ]
    text = "\n".join(lines)
    (out / "probe.md").write_text(text)
    return text


def main(argv=None) -> None:
    args = parse_args(argv)
    out = pathlib.Path(args.out)
    if args.table_only:
        print(write_table(out))
        return
    torch.set_num_threads(args.threads)
    (out / "records").mkdir(parents=True, exist_ok=True)
    command = command_line("benchmarks/representation_probe.py", argv)
    try:  # an unknown field or value stops the script before any replay is built
        config = parse_overrides(args.config)
        resolved_overrides = {variant: variant_overrides(variant, args.preset, config) for variant in args.variants}
    except (TypeError, ValueError) as error:
        raise SystemExit(f"--config: {error}") from error
    for task in args.tasks:
        spec = replay_spec(task, args.seed, args.replay_kwarg)
        folder = build_probe_replay(spec, args.cache)
        episodes = json.loads((folder / "episodes.json").read_text())
        for variant in args.variants:
            algo = VARIANTS[variant][0]
            budget = get_config(args.preset, **resolved_overrides[variant]).ae_init_updates
            changed = algo == "mwm" and args.ae_updates not in (None, budget)
            name = row_name(variant, config, args.ae_updates if changed else None)
            for amp in args.amp:
                resolved = resolve_amp(amp, "cpu")
                path = out / "records" / f"{task}_{replay_kind(spec)}_{name}_{resolved}.json"
                if path.exists():
                    print(f"{path.name}: recorded; skipped")
                    continue
                overrides = {**resolved_overrides[variant], "amp": resolved}
                print(f"{task} {name} {resolved}", flush=True)
                result = run_probe(
                    folder,
                    algo,
                    args.preset,
                    overrides,
                    ae_updates=args.ae_updates,
                    wm_updates=args.wm_updates,
                    log_every=args.log_every,
                    modes=tuple(args.modes),
                    seed=args.seed,
                )
                record = {
                    "task": task,
                    "replay_kind": replay_kind(spec),
                    "variant": name,
                    "base_variant": variant,
                    "algo": algo,
                    "amp": resolved,
                    "preset": args.preset,
                    "overrides": overrides,
                    "settings": {
                        key: getattr(args, key) for key in ("ae_updates", "wm_updates", "log_every", "settle", "seed")
                    },
                    "command": command,
                    "environment": environment_record("cpu", args.preset, resolved),
                    "replay": episodes,
                    "summary": summarize_probe(result, args.settle),
                    "result": result,
                }
                write_record(path, record)
                print(f"wrote {path}")
    print(write_table(out))


if __name__ == "__main__":
    main()
