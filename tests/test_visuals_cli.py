"""Pictures of what the agent learned, and the command line."""

import gymnasium as gym
import imageio
import pytest
import torch
from stable_baselines3.common.logger import Image, KVWriter, Logger, Video

from sb3_mwm import MWM, DreamerV2
from sb3_mwm.cli import main
from sb3_mwm.common.callbacks import ProgressLines, RolloutVideoCallback, progress_arguments
from sb3_mwm.common.visuals import prediction_video, reconstruction_grid
from sb3_mwm.dreamerv2.dreamerv2 import DREAMERV2_OVERRIDES
from sb3_mwm.dreamerv2.policies import DreamerV2Policy
from sb3_mwm.mwm.policies import MWMPolicy
from tests.helpers import ACTION_SPACE, OBS_SPACE, random_batch, tiny_config
from tests.pointmass import PixelPointMass

FAST = dict(preset="tiny", learning_starts=40, ae_init_updates=2, batch_length=8, batch_size=2, ae_batch_size=8)
ENV_ID = "PixelPointMassTest-v0"
if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point="tests.pointmass:PixelPointMass", kwargs={"episode_length": 20})


class Capture(KVWriter):
    """An SB3 output format that keeps every value it is given."""

    def __init__(self):
        self.values = {}

    def write(self, key_values, key_excluded, step=0):
        self.values.update(key_values)


@pytest.mark.parametrize(
    "policy",
    [
        lambda: MWMPolicy(OBS_SPACE, ACTION_SPACE, config=tiny_config()),
        lambda: DreamerV2Policy(OBS_SPACE, ACTION_SPACE, config=tiny_config(**DREAMERV2_OVERRIDES)),
    ],
    ids=["mwm", "dreamerv2"],
)
def test_open_loop_predictions_shapes_and_range(policy):
    out = policy().open_loop(random_batch(batch=2, length=9), context=5)
    assert out["true"].shape == out["predicted"].shape == (2, 9, 3, 64, 64)
    assert out["predicted"].min() >= 0 and out["predicted"].max() <= 1
    video = prediction_video(out["true"], out["predicted"])
    assert video.shape == (1, 9, 3, 3 * 64, 2 * 64) and video.min() >= 0 and video.max() <= 1


def test_reconstruction_grid_rows():
    policy = MWMPolicy(OBS_SPACE, ACTION_SPACE, config=tiny_config())
    frames = torch.randint(0, 256, (5, 3, 64, 64), dtype=torch.uint8)
    grid = reconstruction_grid(policy.autoencoder, frames)
    assert grid.shape == (3, 3 * 64, 5 * 64) and grid.min() >= 0 and grid.max() <= 1
    assert torch.allclose(grid[:, :64, :64], frames[0].float() / 255)  # the first row is the input
    # The masked row, as (C, token row, pixel row, frame, token column, pixel column): 48 of 64 tokens grey.
    masked = grid[:, 64:128].reshape(3, 8, 8, 5, 8, 8)
    grey = (masked - 0.3).abs().amax(dim=(0, 2, 5)) < 1e-6  # (token row, frame, token column)
    assert (grey.sum(dim=(0, 2)) == 48).all()


@pytest.mark.parametrize("algo", [MWM, DreamerV2], ids=["mwm", "dreamerv2"])
def test_images_logged_during_training(algo):
    capture = Capture()
    fast = {**FAST, "pretrain_updates": 2} if algo is DreamerV2 else FAST  # DreamerV2 pretrains 100 by default
    model = algo(PixelPointMass(episode_length=20), log_images_every=2, seed=0, **fast)
    model.set_logger(Logger(None, [capture]))
    model.learn(60, log_interval=1)  # values reach the outputs when the logger dumps, at episode ends
    video = capture.values["images/open_loop"]
    assert isinstance(video, Video) and video.frames.shape[:3] == (1, 50, 3) and video.frames.max() <= 1  # 5 + 45
    assert video.frames.shape[3:] == (3 * 64, 4 * 64)  # rows true / predicted / error, 4 sequences
    if algo is MWM:
        grid = capture.values["images/reconstruction"]
        assert isinstance(grid, Image) and grid.image.shape == (3, 3 * 64, 8 * 64)
    assert all(not key.startswith("images/") for key in Capture().values)


def test_rollout_video_callback():
    capture = Capture()
    model = MWM(PixelPointMass(episode_length=20), seed=0, **FAST)
    model.set_logger(Logger(None, [capture]))
    model.learn(30, callback=RolloutVideoCallback(PixelPointMass(episode_length=20), every=25))
    model.logger.dump(model.num_timesteps)
    video = capture.values["eval/rollout"]
    assert video.frames.shape == (1, 21, 3, 64, 64)  # the reset frame and 20 steps


class SlowPointMass(PixelPointMass):
    """The point mass at ~100 steps/s, so that a short run lasts long enough for timed progress lines."""

    def step(self, action):
        import time

        time.sleep(0.01)
        return super().step(action)


def test_progress_lines_keep_coming_without_a_terminal_also_during_the_autoencoder_initialisation():
    import io
    import re

    out = io.StringIO()
    # 200 AE-only updates take several of the 0.2 s intervals: lines must appear while no env step runs.
    model = MWM(SlowPointMass(episode_length=20), seed=0, **{**FAST, "ae_init_updates": 200})
    model.learn(80, **progress_arguments(0.2, stream=out))
    lines = out.getvalue().splitlines()
    assert len(lines) >= 4
    assert all(re.match(r"[\d,]+/80 policy steps \(\d+ %\) \| [\d.]+ steps/s", line) for line in lines)
    assert any("autoencoder initialisation" in line and "/200 updates" in line for line in lines)
    assert lines[-1].startswith("80/80 policy steps (100 %)") and "min left" not in lines[-1]
    assert any("last " in line and "episodes: return" in line for line in lines)  # 20-step episodes ended
    # On a terminal, SB3's bar; an interval must be positive.
    tty = io.StringIO()
    tty.isatty = lambda: True
    assert progress_arguments(stream=tty) == {"progress_bar": True}
    with pytest.raises(ValueError, match="interval must be > 0"):
        ProgressLines(0)


def test_cli_envs_lists_the_fifty_metaworld_ids(capsys):
    assert main(["envs"]) == 0
    out = capsys.readouterr().out
    assert "metaworld (50)" in out and out.count("  MetaWorld") == 50 and "MetaWorldPush-v2" in out


def test_cli_train_eval_video_end_to_end(tmp_path, capsys):
    model = str(tmp_path / "model")
    settings = ["-c", "learning_starts=40", "-c", "ae_init_updates=2", "-c", "batch_length=8", "-c", "batch_size=2"]
    assert (
        main(["train", ENV_ID, "--steps", "60", "--preset", "tiny", "--save", model, "--no-progress", *settings]) == 0
    )
    assert (tmp_path / "model.zip").exists()
    assert main(["eval", model + ".zip", ENV_ID, "--episodes", "2"]) == 0
    assert "mean return" in capsys.readouterr().out
    video = tmp_path / "rollout.mp4"
    figures = tmp_path / "figures"
    args = ["video", model, ENV_ID, "--out", str(video), "--predictions", "--size", "64", "--figures", str(figures)]
    assert main(args) == 0
    reader = imageio.get_reader(video)
    frames = [frame for frame in reader]
    assert len(frames) == 21 and frames[0].shape == (64, 128, 3)  # rollout | predictions side by side
    assert (figures / "reconstruction.png").exists() and (figures / "open_loop.png").exists()
    assert (
        main(
            [
                "train",
                ENV_ID,
                "--algo",
                "dreamerv2",
                "--steps",
                "45",
                "--preset",
                "tiny",
                "--save",
                str(tmp_path / "dv2"),
                "--no-progress",
                *settings,
                "-c",
                "pretrain_updates=2",
            ]
        )
        == 0
    )
    assert main(["eval", str(tmp_path / "dv2"), ENV_ID, "--episodes", "1"]) == 0


def test_cli_errors_are_clear(tmp_path, capsys):
    assert main(["eval", str(tmp_path / "missing.zip"), ENV_ID]) == 2
    assert "No saved model" in capsys.readouterr().err
    assert main(["train", "MetaWorldPushh-v2", "--steps", "1"]) == 2
    assert "Unknown env id 'MetaWorldPushh-v2'" in capsys.readouterr().err
    model = MWM(PixelPointMass(episode_length=20), **FAST)
    model.save(tmp_path / "point")
    assert main(["eval", str(tmp_path / "point.zip"), "MetaWorldReach-v2", "--episodes", "1", "--fast-render"]) == 2
    assert "does not fit this env" in capsys.readouterr().err
    assert main(["train", ENV_ID, "-c", "mask_ration=0.5", "--no-progress"]) == 2
    assert "Unknown MWM option" in capsys.readouterr().err
