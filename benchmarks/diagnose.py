"""Where does a run break? Its world model's fit on recorded episodes, for MWM and DreamerV2 side by side.

    python benchmarks/diagnose.py RUN [RUN ...] --out DIR [--episodes 20] [--threads 1]

Each RUN is a benchmark run folder holding ``checkpoint.zip`` and ``replay/`` (a finished run keeps both
with ``--keep-replay``). Every run's model is read against ``--episodes`` episodes of every run's replay
(the newest, or ``--pick spread`` from the oldest to the newest): its own episodes show how well it fits
what it trained on, the other method's show it on states its own policy may never have reached (e.g.
DreamerV2's successes). Writes ``diagnostics.json`` (every measure, with provenance), ``diagnostics.md``
(the table) and ``diagnostics.png`` (open-loop reward R² and target explained variance against the
imagined step). The measures: ``sb3_mwm/diagnostics.py``.
"""

from __future__ import annotations

import argparse
import pathlib
import time

import torch

from sb3_mwm.benchmarking import provenance, write_record
from sb3_mwm.diagnostics import load_run_model, replay_episodes, world_model_diagnostics


def table(records: list[dict]) -> list[str]:
    """Markdown rows: one per (model, episodes) pair, runs named by their method where that tells them apart."""
    names = short_names(sorted({r["model"] for r in records} | {r["episodes_of"] for r in records}))
    lines = [
        "| model (policy steps) | episodes of | steps | mean / max reward | reward R² (filter) | "
        "symlog R² / top-10 % mean, error | "
        "AE reward R², masked / unmasked | target expl., episode / overall "
        "(filter) | KL | value corr | reward R² open loop h1 / h5 / h15 | target expl. h15, episode / overall | "
        "imagined / real return (corr) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in records:
        f, o, ae = r["filtering"], r["open_loop"], r["autoencoder"]
        ae_cell = f"{ae['reward_r2_masked']:.2f} / {ae['reward_r2_unmasked']:.2f}" if ae else "–"
        r2 = " / ".join(f"{o['reward_r2'][h]:.2f}" for h in (0, 4, len(o["reward_r2"]) - 1))
        expl = f"{o['target_explained'][-1]:.2f} / {o['target_explained_overall'][-1]:.2f}"
        lines.append(
            f"| {names[r['model']]} ({r['model_steps'] // 1000}K) | {names[r['episodes_of']]} | {r['steps']:,} | "
            f"{r['mean_reward']:.2f} / {r['max_reward']:.2f} | {f['reward_r2']:.2f} | "
            f"{f['reward_r2_symlog']:.2f} / {f['reward_top']:.1f}, {f['reward_bias_top']:+.1f} | {ae_cell} | "
            f"{f['target_explained']:.2f} / {f['target_explained_overall']:.2f} | "
            f"{f['kl']:.2f} | {f['value_corr']:.2f} | {r2} | {expl} | "
            f"{o['predicted_return']:.1f} / {o['real_return']:.1f} ({o['return_corr']:.2f}) |"
        )
    return lines


def short_names(names: list[str]) -> dict[str, str]:
    """Run folder -> its method (``mwm_metaworld_reach_seed0`` -> ``mwm``) where that tells them apart."""
    short = {name: name.split("_")[0] for name in names}
    return short if len(set(short.values())) == len(short) else {name: name for name in names}


def plot(records: list[dict], path: pathlib.Path) -> None:
    """Open-loop reward R² and target explained variance against the imagined step (below -0.5 off the plot)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    names = short_names(sorted({r["model"] for r in records} | {r["episodes_of"] for r in records}))
    for r in records:
        steps = range(1, len(r["open_loop"]["reward_r2"]) + 1)
        label = f"{names[r['model']]} model, {names[r['episodes_of']]} episodes"
        style = "-" if r["model"] == r["episodes_of"] else "--"
        axes[0].plot(steps, r["open_loop"]["reward_r2"], style, label=label)
        axes[1].plot(steps, r["open_loop"]["target_explained_overall"], style, label=label)
    axes[0].set(title="reward R², open loop", xlabel="imagined step", ylim=(-0.5, 1.0))
    axes[1].set(title="target explained variance (overall), open loop", xlabel="imagined step", ylim=(-0.5, 1.0))
    for axis in axes:
        axis.axhline(0.0, color="grey", linewidth=0.5)
        axis.grid(alpha=0.3)
    figure.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=2, fontsize=8)
    figure.tight_layout(rect=(0, 0.12, 1, 1))
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(argv=None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", help="run folders with checkpoint.zip and replay/")
    parser.add_argument("--out", required=True, help="folder for diagnostics.json / .md / .png")
    parser.add_argument("--episodes", type=int, default=20, help="complete episodes read from each replay")
    parser.add_argument(
        "--pick", choices=("last", "spread"), default="last", help="the newest episodes, or spread over the replay"
    )
    parser.add_argument("--context", type=int, default=5, help="observed steps before each open-loop window")
    parser.add_argument("--stride", type=int, default=5, help="steps between open-loop windows")
    parser.add_argument("--no-cross", action="store_true", help="read each model only on its own episodes")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    started = time.time()
    started_from = provenance("benchmarks/diagnose.py", argv)  # before this run rewrites its (tracked) outputs
    folders = [pathlib.Path(run) for run in args.runs]
    for folder in folders:
        if not (folder / "replay" / "meta.json").exists():
            raise SystemExit(f"{folder} has no saved replay (replay/meta.json): run it with --keep-replay")
    episodes = {folder.name: replay_episodes(folder / "replay", args.episodes, args.pick) for folder in folders}
    records = []
    for folder in folders:
        try:
            model = load_run_model(folder)
        except (FileNotFoundError, ValueError) as error:
            raise SystemExit(str(error)) from error
        for source, recorded in episodes.items():
            if args.no_cross and source != folder.name:
                continue
            measured = world_model_diagnostics(model.policy, recorded, context=args.context, stride=args.stride)
            records.append(
                {"model": folder.name, "model_steps": int(model.num_timesteps), "episodes_of": source, **measured}
            )
            print(table(records[-1:])[-1], flush=True)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"Runs: {', '.join(f'`{folder.name}`' for folder in folders)}.", "", *table(records)]
    (out / "diagnostics.md").write_text("\n".join(lines) + "\n")
    plot(records, out / "diagnostics.png")
    record = {
        **started_from,
        "threads": args.threads,
        "seconds": time.time() - started,
        "results": records,
    }
    write_record(out / "diagnostics.json", record)
    print("\n".join(lines))
    print(f"Wrote {out / 'diagnostics.json'}, diagnostics.md and diagnostics.png")
    return records


if __name__ == "__main__":
    main()
