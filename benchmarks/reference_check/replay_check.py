"""What each side trains on: the authors' replay against ours, fed the same stream of episodes.

    python benchmarks/reference_check/replay_check.py --mwm-src ../MWM/mwm     # needs .venv-tf (setup_tf.sh)

Both replays take the same synthetic stream (``--episodes`` Meta-World-length episodes of 251 steps, the reset
step included, then half an unfinished one), each step marked with its episode and step. The authors' replay
(``younggyoseo/MWM``'s ``common.Replay``, run by ``authors_replay.py`` in the TensorFlow venv) draws world-model
sequences (``dataset``: 50 steps) and AE chunks (``mae_dataset``: 32 steps, 32 of them an AE batch); ours
(:class:`~sb3_mwm.common.buffers.SequenceReplayBuffer`) draws world-model windows and AE frames as MWM trains
on them (and, for the AE, as ``ae_batch_from="frames"`` draws them). Compared: where windows start and how
often they end at an episode's end, where ``is_first`` is set, whether the unfinished episode is drawn, and
which steps the AE's batches hold (how far into the episode, how many distinct episodes a batch holds).
Writes ``replay.json`` and ``replay.md`` under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import tempfile

import numpy as np
from gymnasium import spaces

from sb3_mwm.benchmarking import provenance, write_record
from sb3_mwm.common.buffers import SequenceReplayBuffer
from sb3_mwm.common.config import get_config

HERE = pathlib.Path(__file__).resolve().parent
LENGTH = 251
"""Steps of a Meta-World episode in the replay: the reset step and 250 policy steps."""


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mwm-src", help="the mwm/ folder of a clone of younggyoseo/MWM")
    parser.add_argument("--tf-python", default=str(HERE.parents[1] / ".venv-tf" / "bin" / "python"))
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--windows", type=int, default=20_000, help="sequences (and AE chunks) drawn a side")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="benchmarks/results/reference_check")
    return parser.parse_args(argv)


def authors_draws(args) -> dict[str, np.ndarray]:
    """(episode, step, is_first) of every step the authors' replay draws."""
    spec = {
        "episodes": args.episodes,
        "length": LENGTH,
        "windows": args.windows,
        "seed": args.seed,
        "replay": {"capacity": 2_000_000, "minlen": 50, "maxlen": 50, "prioritize_ends": True},
        "dataset": {"batch": 50, "length": 50},
        "mae_dataset": {"batch": 32, "length": 32},
    }
    with tempfile.TemporaryDirectory() as folder:
        spec_path, out = pathlib.Path(folder) / "spec.json", pathlib.Path(folder) / "replay.npz"
        spec_path.write_text(json.dumps(spec))
        env = {**os.environ, "AUTHORS_SRC": str(pathlib.Path(args.mwm_src).resolve())}
        subprocess.run([args.tf_python, str(HERE / "authors_replay.py"), str(spec_path), str(out)], check=True, env=env)
        return dict(np.load(out))


def our_draws(args, ae_window: int | None) -> dict[str, np.ndarray]:
    """(episode, step, is_first) of every step our replay draws: 50-step windows, and AE batches of 1 024
    frames drawn in ``ae_window``-step windows (MWM's default, ``ae_batch_from="windows"``) or uniformly."""
    # Each frame's three channels hold its episode (two bytes) and its step.
    buffer = SequenceReplayBuffer(
        1_000_000, spaces.Box(0, 255, (3, 1, 1), np.uint8), spaces.Box(-1, 1, (1,), np.float32), seed=args.seed
    )

    def frame(episode: int, step: int) -> np.ndarray:
        return np.array([episode // 256, episode % 256, step], np.uint8).reshape(1, 3, 1, 1)

    for episode in range(args.episodes + 1):
        steps = LENGTH if episode < args.episodes else LENGTH // 2
        for step in range(1, steps):
            done = step == LENGTH - 1
            infos = [{"TimeLimit.truncated": True} if done else {}]
            buffer.add(frame(episode, step - 1), frame(episode, step), np.zeros((1, 1)), np.zeros(1), [done], infos)

    def decode(frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        frames = frames.astype(np.int64)
        return frames[..., 0, 0, 0] * 256 + frames[..., 1, 0, 0], frames[..., 2, 0, 0]

    windows = buffer.sample(args.windows, 50)
    episode, step = decode(np.asarray(windows.observation))
    frames, _ = buffer.sample_frames(args.windows * 32, ae_window)
    ae_episode, ae_step = decode(np.asarray(frames).reshape(args.windows, 32, 3, 1, 1))
    return {
        "dataset/episode": episode,
        "dataset/step": step,
        "dataset/is_first": np.asarray(windows.is_first),
        "mae_dataset/episode": ae_episode,
        "mae_dataset/step": ae_step,
    }


def statistics(draws: dict[str, np.ndarray], episodes: int) -> dict:
    """What a side's draws say: window starts and ends, flags, the unfinished episode, the AE's steps."""
    step, episode = draws["dataset/step"], draws["dataset/episode"]
    ae_step, ae_episode = draws["mae_dataset/step"], draws["mae_dataset/episode"]
    batches = ae_episode.reshape(-1, 32 * 32)  # 32 chunks of 32 steps (ours: 1 024 frames) an AE batch
    stats = {
        "wm_windows_ending_at_episode_end": float((step[:, -1] == LENGTH - 1).mean()),
        "wm_windows_starting_at_reset": float((step[:, 0] == 0).mean()),
        "wm_mean_start_step": float(step[:, 0].mean()),
        "wm_is_first_only_at_window_start": bool((draws["dataset/is_first"][:, 1:] == (step[:, 1:] == 0)).all()),
        "wm_share_from_unfinished_episode": float((episode == episodes).mean()),
        "ae_mean_step": float(ae_step.mean()),
        "ae_share_in_last_50_steps": float((ae_step >= LENGTH - 50).mean()),
        "ae_share_of_reset_frames": float((ae_step == 0).mean()),
        "ae_distinct_episodes_a_batch": float(np.mean([len(np.unique(b)) for b in batches])),
        "ae_share_from_unfinished_episode": float((ae_episode == episodes).mean()),
    }
    if "dataset/is_first" in draws:
        stats["wm_is_first_at_window_start"] = bool(draws["dataset/is_first"][:, 0].all())
    return stats


ROWS = {
    "wm_windows_ending_at_episode_end": "world-model windows ending at an episode's end",
    "wm_windows_starting_at_reset": "world-model windows starting at a reset step",
    "wm_mean_start_step": "mean step a world-model window starts at",
    "wm_is_first_at_window_start": "`is_first` set on every window's first step",
    "wm_is_first_only_at_window_start": "`is_first` elsewhere only on reset steps",
    "wm_share_from_unfinished_episode": "share of world-model steps from the unfinished episode",
    "ae_mean_step": "mean step of an AE frame",
    "ae_share_in_last_50_steps": "share of AE frames in an episode's last 50 steps (uniform: 0.20)",
    "ae_share_of_reset_frames": "share of AE frames that are reset frames",
    "ae_distinct_episodes_a_batch": "distinct episodes in an AE batch of 1 024 frames (of {episodes})",
    "ae_share_from_unfinished_episode": "share of AE frames from the unfinished episode",
}


def main(argv=None) -> None:
    args = parse_args(argv)
    if not args.mwm_src or not (pathlib.Path(args.mwm_src) / "common" / "replay.py").exists():
        raise SystemExit("--mwm-src must be the mwm/ folder of a clone of younggyoseo/MWM")
    record = provenance("benchmarks/reference_check/replay_check.py", argv)
    window = get_config("metaworld").ae_window
    sides = {
        "authors": statistics(authors_draws(args), args.episodes),
        "ours": statistics(our_draws(args, window), args.episodes),
        "frames": statistics(our_draws(args, None), args.episodes),
    }
    record |= {"episodes": args.episodes, "episode_length": LENGTH, "windows": args.windows, "statistics": sides}
    out = pathlib.Path(args.out)
    write_record(out / "replay.json", record)
    lines = [
        "# What each side trains on: the authors' replay against ours",
        "",
        f"The same stream of {args.episodes} episodes of {LENGTH} steps and half an unfinished one; "
        f"{args.windows} world-model windows of 50 steps and as many AE chunks of 32 steps a side (the authors' "
        "`dataset` and `mae_dataset`; ours as MWM samples them). Rebuild: `python "
        "benchmarks/reference_check/replay_check.py --mwm-src <clone of younggyoseo/MWM>/mwm`.",
        "",
        '| | authors (`younggyoseo/MWM`) | ours | ours, `ae_batch_from="frames"` |',
        "|---|---|---|---|",
    ]
    for key, label in ROWS.items():
        cells = [sides[side].get(key) for side in ("authors", "ours", "frames")]
        cells = ["–" if c is None else (str(c) if isinstance(c, bool) else f"{c:.3g}") for c in cells]
        lines.append(f"| {label.format(episodes=args.episodes)} | " + " | ".join(cells) + " |")
    (out / "replay.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
