"""Command line: train, evaluate and watch agents without writing code.

python -m sb3_mwm envs
python -m sb3_mwm train MetaWorldReach-v2 --steps 3000 --preset tiny --save reach
python -m sb3_mwm eval reach.zip MetaWorldReach-v2 --episodes 5
python -m sb3_mwm video reach.zip MetaWorldReach-v2 --out reach.mp4 --predictions
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys

import numpy as np


class CLIError(Exception):
    """A user error: printed without a traceback, exit code 2."""


def _algorithms():
    from sb3_mwm import ALGORITHMS

    return ALGORITHMS


def _make_env(env_id: str, fast_render: bool, **kwargs):
    import gymnasium as gym

    import sb3_mwm  # noqa: F401  (registers our ids)

    if env_id not in gym.registry:
        raise CLIError(f"Unknown env id {env_id!r}: `python -m sb3_mwm envs` lists the registered ids.")
    spec = gym.registry[env_id]
    if spec.entry_point and str(spec.entry_point).startswith("sb3_mwm.envs"):
        kwargs["fast_render"] = fast_render
    return gym.make(env_id, **kwargs)


def _parse_overrides(pairs: list[str]) -> dict:
    from sb3_mwm.common.config import parse_overrides

    try:
        return parse_overrides(pairs)
    except ValueError as error:
        raise CLIError(f"--config: {error}") from error


def load_model(path: str, env):
    """:func:`sb3_mwm.loading.load_model`, its errors as the command line's."""
    from sb3_mwm.loading import load_model as load

    try:
        return load(path, env)
    except (FileNotFoundError, ValueError) as error:
        raise CLIError(str(error)) from error


def cmd_envs(args) -> None:
    from sb3_mwm.envs import registered_ids

    for suite, ids in registered_ids().items():
        print(f"{suite} ({len(ids)})")
        for env_id in ids:
            print(f"  {env_id}")


def cmd_train(args) -> None:
    env = _make_env(args.env_id, args.fast_render)
    algorithm = _algorithms()[args.algo]
    try:
        model = algorithm(
            env,
            preset=args.preset,
            seed=args.seed,
            device=args.device,
            tensorboard_log=args.tensorboard,
            log_images_every=args.log_images_every,
            verbose=args.verbose,
            **_parse_overrides(args.config),
        )
    except (TypeError, ValueError) as error:
        raise CLIError(str(error)) from error
    print(f"{args.algo} ({model.config.preset} preset) on {args.env_id} for {args.steps} policy steps, {model.device}")
    if args.progress:  # a bar on a terminal, else a line a minute
        from sb3_mwm.common.callbacks import progress_arguments

        model.learn(args.steps, **progress_arguments())
    else:
        model.learn(args.steps)
    model.save(args.save)
    print(f"Saved to {args.save if str(args.save).endswith('.zip') else str(args.save) + '.zip'}")
    env.close()


def cmd_eval(args) -> None:
    from sb3_mwm.common.visuals import rollout

    env = _make_env(args.env_id, args.fast_render)
    model = load_model(args.model, env)
    episodes = rollout(model, env, episodes=args.episodes, deterministic=True, seed=args.seed)
    returns = np.array([e["return"] for e in episodes])
    successes = np.array([e["success"] for e in episodes], float)
    print(
        f"episodes {len(episodes)}  mean return {returns.mean():.2f} +/- {returns.std():.2f}  "
        f"success rate {successes.mean():.2f}"
    )
    env.close()


def cmd_video(args) -> None:
    from sb3_mwm.common.visuals import episode_batch, rollout, write_video

    size = (args.size, args.size)
    env = _make_env(
        args.env_id, args.fast_render, **({"render_size": size} if args.env_id.startswith(("MetaWorld", "DMC")) else {})
    )
    model = load_model(args.model, env)
    episodes = rollout(model, env, episodes=args.episodes, deterministic=True, seed=args.seed, render=True)
    frames = np.concatenate([e["frames"] for e in episodes])
    if frames.shape[1:3] != size:
        frames = np.stack([_resize(frame, size) for frame in frames])
    if args.predictions or args.figures:
        from sb3_mwm.common.visuals import to_uint8_hwc

        predictions = []
        for episode in episodes:
            out = model.policy.open_loop(episode_batch(model, episode), context=args.context)
            predictions.append(to_uint8_hwc(out["predicted"][0]))
        predicted = np.stack([_resize(f, size) for f in np.concatenate(predictions)])
        if args.predictions:
            frames = np.concatenate([frames, predicted], axis=2)  # rollout | open-loop prediction
        if args.figures:
            _write_figures(model, episodes[0], pathlib.Path(args.figures))
    out = pathlib.Path(args.out)
    if out.parent and not out.parent.exists():
        out.parent.mkdir(parents=True)
    write_video(out, frames, fps=args.fps)
    print(f"Wrote {out} ({len(frames)} frames of {frames.shape[2]}x{frames.shape[1]})")
    env.close()


def _write_figures(model, episode, folder) -> None:
    """The docs' pictures: the AE's reconstruction grid and an open-loop prediction strip."""
    import imageio
    import torch

    from sb3_mwm.common.visuals import episode_batch, prediction_video, reconstruction_grid, to_uint8_hwc

    folder.mkdir(parents=True, exist_ok=True)
    batch = episode_batch(model, episode)
    if hasattr(model.policy, "autoencoder"):
        frames = batch["observation"][0, :: max(len(episode["actions"]) // 8, 1)][:8]
        grid = reconstruction_grid(model.policy.autoencoder, frames)
        imageio.imwrite(folder / "reconstruction.png", _upscale(to_uint8_hwc(grid), 2))
    out = model.policy.open_loop(batch, context=5)
    steps = list(range(0, out["true"].shape[1], max(out["true"].shape[1] // 10, 1)))[:10]
    video = prediction_video(out["true"][:, steps], out["predicted"][:, steps])[0]  # (S, C, 3H, W)
    strip = torch.cat(list(video), -1)
    imageio.imwrite(folder / "open_loop.png", _upscale(to_uint8_hwc(strip), 2))
    print(f"Wrote {folder / 'reconstruction.png'} and {folder / 'open_loop.png'}")


def _upscale(image: np.ndarray, factor: int) -> np.ndarray:
    return np.repeat(np.repeat(image, factor, 0), factor, 1)


def _resize(frame: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resize of an (H, W, C) frame."""
    rows = (np.arange(size[0]) * frame.shape[0] / size[0]).astype(int)
    cols = (np.arange(size[1]) * frame.shape[1] / size[1]).astype(int)
    return frame[rows][:, cols]


def build_parser() -> argparse.ArgumentParser:
    """The ``sb3-mwm`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="sb3-mwm", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    commands = parser.add_subparsers(dest="command", required=True)

    envs = commands.add_parser("envs", help="list every registered env id")
    envs.set_defaults(run=cmd_envs)

    train = commands.add_parser("train", help="train an agent and save it")
    train.add_argument("env_id")
    train.add_argument("--algo", choices=["mwm", "dreamerv2"], default="mwm")
    train.add_argument("--steps", type=int, default=3000, help="policy steps (each 2 env steps)")
    train.add_argument("--preset", default=None, help="metaworld | dmc | rlbench | tiny (default: from the env id)")
    train.add_argument("--tensorboard", default=None, help="TensorBoard log folder")
    train.add_argument("--log-images-every", type=int, default=0, help="log pictures every N training iterations")
    train.add_argument("--save", default="model", help="where to save the model (.zip)")
    train.add_argument("--config", "-c", action="append", default=[], metavar="KEY=VALUE", help="any MWMConfig field")
    train.add_argument("--seed", type=int, default=0)
    train.add_argument("--device", default="auto")
    train.add_argument("--verbose", type=int, default=0)
    train.add_argument("--fast-render", action=argparse.BooleanOptionalAction, default=False)
    train.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="a progress bar on a terminal, else a progress line every minute",
    )
    train.set_defaults(run=cmd_train)

    evaluate = commands.add_parser("eval", help="evaluate a saved model (deterministic actions)")
    evaluate.add_argument("model")
    evaluate.add_argument("env_id")
    evaluate.add_argument("--episodes", type=int, default=10)
    evaluate.add_argument("--seed", type=int, default=0)
    evaluate.add_argument("--fast-render", action=argparse.BooleanOptionalAction, default=False)
    evaluate.set_defaults(run=cmd_eval)

    video = commands.add_parser("video", help="record a rollout (and the model's predictions) to a video")
    video.add_argument("model")
    video.add_argument("env_id")
    video.add_argument("--out", required=True, help="output .mp4 or .gif")
    video.add_argument("--episodes", type=int, default=1)
    video.add_argument("--predictions", action="store_true", help="show the open-loop predictions beside the rollout")
    video.add_argument("--context", type=int, default=5, help="observed frames before the predictions go open-loop")
    video.add_argument("--figures", default=None, help="also write reconstruction.png and open_loop.png to this folder")
    video.add_argument("--size", type=int, default=256)
    video.add_argument("--fps", type=int, default=20)
    video.add_argument("--seed", type=int, default=0)
    video.add_argument("--fast-render", action=argparse.BooleanOptionalAction, default=False)
    video.set_defaults(run=cmd_video)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m sb3_mwm`` and the ``sb3-mwm`` script."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    args = build_parser().parse_args(argv)
    try:
        args.run(args)
    except CLIError as error:
        print(f"sb3-mwm: error: {error}", file=sys.stderr)
        return 2
    return 0
