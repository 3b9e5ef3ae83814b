"""The paper's ablations and variants, each one switch away."""

import numpy as np
import pytest
import torch

from sb3_mwm import MWM, DreamerV2
from sb3_mwm.common.config import get_config
from sb3_mwm.dreamerv2.dreamerv2 import DREAMERV2_OVERRIDES
from sb3_mwm.dreamerv2.policies import DreamerV2Policy
from sb3_mwm.mwm.autoencoder import MaskedAutoencoder
from sb3_mwm.mwm.policies import MWMPolicy
from tests.helpers import ACTION_SPACE, OBS_SPACE, random_batch, tiny_config
from tests.pointmass import PixelPointMass

FAST = dict(preset="tiny", learning_starts=40, ae_init_updates=3, batch_length=8, batch_size=2, ae_batch_size=8)


@pytest.mark.parametrize(
    "overrides",
    [
        {"mask_type": "pixel"},
        {"mask_ratio": 0.0},
        {"mask_ratio": 0.5},
        {"wm_input": "cls"},
        {"ae_reward_head": False},
        {"ae_depth": 2, "ae_width": 48, "ae_decoder_depth": 2},
        {"freeze_autoencoder": True},
    ],
    ids=["pixel-masking", "plain-ae", "mask-0.5", "cls-only", "no-ae-reward", "ae-size", "frozen-ae"],
)
def test_every_mwm_option_constructs_and_updates(overrides):
    policy = MWMPolicy(OBS_SPACE, ACTION_SPACE, config=tiny_config(**overrides))
    batch = random_batch()
    if not overrides.get("freeze_autoencoder"):
        metrics = policy.autoencoder_update(batch["observation"].flatten(0, 1), batch["reward"].flatten())
        assert ("ae_reward_loss" in metrics) == overrides.get("ae_reward_head", True)
    post, metrics = policy.world_model_update(batch)
    metrics.update(policy.behavior_update(post))
    assert all(torch.isfinite(v) for v in metrics.values())


def test_bad_option_values_are_clear_errors():
    with pytest.raises(ValueError, match="mask_type must be one of"):
        get_config("tiny", mask_type="patch")
    with pytest.raises(ValueError, match="wm_input must be one of"):
        get_config("tiny", wm_input="mean")
    with pytest.raises(ValueError, match="mask_ratio must be in"):
        get_config("tiny", mask_ratio=1.0)
    # Types, sizes and ranges too, before any network is built.
    for bad, message in [
        ({"batch_size": 0}, "batch_size must be >= 1"),
        ({"batch_size": 8.5}, "batch_size must be an integer, got 8.5"),
        ({"amp": True}, "amp must be a string"),
        ({"compile": "yes"}, "compile must be True or False"),
        ({"model_lr": -1e-4}, "model_lr must be a number >= 0"),
        ({"free_bits": float("nan")}, "free_bits must be a number >= 0"),
        ({"gamma": 1.5}, r"gamma must be in \[0, 1\]"),
        ({"reward_norm_momentum": 1.0}, "reward_norm_momentum must be in"),
        ({"actor_min_std": 2.0}, "actor_min_std 2.0 exceeds actor_max_std"),
        ({"stem_channels": (8, 16)}, "stem_channels must be three positive ints"),
    ]:
        with pytest.raises(ValueError, match=message):
            get_config("tiny", **bad)
    # A whole float (1e6 from a YAML file) stands for an int; None turns the reward normalisation off.
    config = get_config("tiny", buffer_size=1e6, reward_norm_momentum=None, mlp_ratio=4)
    assert config.buffer_size == 1_000_000 and isinstance(config.buffer_size, int)


def test_pixel_masking_keeps_the_right_number_of_patches():
    ae = MaskedAutoencoder(tiny_config(mask_type="pixel", mask_ratio=0.75))
    assert isinstance(ae.stem, torch.nn.Conv2d) and ae.stem.kernel_size == (8, 8) and ae.stem.stride == (8, 8)
    frames = torch.randint(0, 256, (4, 3, 64, 64), dtype=torch.uint8)
    tokens, ids_keep = ae.encode(frames, 0.75)
    assert tokens.shape == (4, 17, 32) and ids_keep.shape == (4, 16)
    # Each kept token sees exactly its own 8x8 pixel patch: changing pixels elsewhere leaves it alone.
    torch.manual_seed(0)
    _, keep = ae.random_mask(1, "cpu", 0.75)
    patch = int(keep[0, 0])
    row, col = divmod(patch, 8)
    other = frames[:1].clone()
    other[..., row * 8 : row * 8 + 8, col * 8 : col * 8 + 8] = 0
    stem_a = ae.stem(ae.normalize(frames[:1])).flatten(2)[..., patch]
    stem_b = ae.stem(ae.normalize(other)).flatten(2)[..., patch]
    untouched = (patch + 1) % 64
    assert not torch.allclose(stem_a, stem_b)
    assert torch.allclose(
        ae.stem(ae.normalize(frames[:1])).flatten(2)[..., untouched],
        ae.stem(ae.normalize(other)).flatten(2)[..., untouched],
    )


def test_cls_only_world_model_shapes():
    config = tiny_config(wm_input="cls")
    policy = MWMPolicy(OBS_SPACE, ACTION_SPACE, config=config)
    batch = random_batch(batch=2, length=4)
    inputs, target = policy.model_inputs(batch["observation"])
    assert inputs.shape == target.shape == (2, 4, 1, config.ae_width)
    assert policy.world_model.decoder(torch.randn(2, 4, config.feature_size)).shape == (2, 4, 1, config.ae_width)
    assert policy.embed_frames(batch["observation"]).shape == (2, 4, config.wm_width)


def test_frozen_ae_does_not_change_during_learn():
    model = MWM(PixelPointMass(episode_length=20), freeze_autoencoder=True, seed=0, **FAST)
    before = {k: v.clone() for k, v in model.policy.autoencoder.state_dict().items()}
    model.learn(80)
    assert model.n_model_updates > 0 and model.n_ae_updates == 0
    after = model.policy.autoencoder.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert "policy.ae_optimizer" not in model._get_torch_save_params()[0]


def test_transferred_ae_reproduces_the_source_features(tmp_path):
    source = MWM(PixelPointMass(episode_length=20), seed=0, **FAST)
    source.learn(60)
    source.save(tmp_path / "source")
    frames = torch.randint(0, 256, (3, 3, 64, 64), dtype=torch.uint8)
    expected = source.policy.autoencoder.features(frames)
    for freeze in (True, False):
        target = MWM(
            PixelPointMass(episode_length=20),
            seed=1,
            autoencoder_from=str(tmp_path / "source"),
            freeze_autoencoder=freeze,
            **FAST,
        )
        assert torch.equal(target.policy.autoencoder.features(frames), expected)
        assert target.ae_initialized  # no AE initialisation phase for a transferred AE
    with pytest.raises(ValueError, match="does not match"):
        MWM(PixelPointMass(), autoencoder_from=str(tmp_path / "source"), **{**FAST, "ae_width": 48})
    with pytest.raises(FileNotFoundError):
        MWM(PixelPointMass(), autoencoder_from=str(tmp_path / "missing"), **FAST)


def test_dreamerv2_with_vit():
    config = tiny_config(**DREAMERV2_OVERRIDES, dreamer_encoder="vit")
    policy = DreamerV2Policy(OBS_SPACE, ACTION_SPACE, config=config)
    batch = random_batch(batch=2, length=4)
    inputs, _ = policy.model_inputs(batch["observation"])
    assert policy.world_model.encoder(inputs).shape == (2, 4, config.ae_width)
    assert policy.world_model.decoder(torch.randn(2, 4, config.feature_size)).shape == (2, 4, 3, 64, 64)
    post, metrics = policy.world_model_update(batch)
    assert np.isfinite(metrics["reconstruction_loss"].item())
    model = DreamerV2(PixelPointMass(episode_length=20), dreamer_encoder="vit", seed=0, pretrain_updates=2, **FAST)
    model.learn(60)
    assert model.n_pretrain_updates == 2 and model.n_model_updates > 2
    assert DreamerV2("MetaWorldPush-v2", dreamer_encoder="vit", _init_setup_model=False).config.dreamer_encoder == "vit"


def _script(name, *args, timeout=600):
    import os
    import pathlib
    import subprocess
    import sys

    script = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / name
    env = {**os.environ, "MUJOCO_GL": "egl"}
    result = subprocess.run(
        [sys.executable, str(script), *map(str, args)], capture_output=True, text=True, timeout=timeout, env=env
    )
    assert result.returncode == 0, result.stdout + result.stderr
    return result.stdout


def test_probe_script_runs_on_a_tiny_model_and_writes_its_table(tmp_path):
    import gymnasium as gym

    model = MWM(gym.make("MetaWorldReach-v2", fast_render=True), preset="tiny")
    model.save(tmp_path / "tiny")
    for probe in ("linear", "mlp"):
        out = tmp_path / probe
        stdout = _script(
            "probe_states.py",
            "--model",
            tmp_path / "tiny.zip",
            "--tasks",
            "reach",
            "push",
            "--frames",
            60,
            "--episode-length",
            30,
            "--fast-render",
            "--probe",
            probe,
            "--epochs",
            2,
            "--out",
            out,
        )
        assert "reach" in stdout and "unseen" in stdout
        lines = (out / "probe.csv").read_text().splitlines()
        assert lines[0] == "task,seen,probe,frames,state_dims,heldout_mse,r2" and len(lines) == 3
        assert (out / "probe.md").exists() and (out / "probe.json").exists()
    assert (tmp_path / "mlp" / "probe_curves.png").exists()


def test_ablations_script_runs_variants_side_by_side(tmp_path):
    stdout = _script(
        "ablations.py",
        "--variants",
        "mwm",
        "mwm-cls",
        "--tasks",
        "reach",
        "--seeds",
        0,
        "--preset",
        "tiny",
        "--fast-render",
        "--budget-scale",
        0.0008,
        "--first-eval",
        300,
        "--eval-every",
        100,
        "--eval-episodes",
        1,
        "--env-kwarg",
        "episode_length=30",
        "-c",
        "learning_starts=100",
        "-c",
        "ae_init_updates=3",
        "-c",
        "train_every=5",
        "-c",
        "batch_length=8",
        "-c",
        "batch_size=2",
        "--poll",
        1,
        "--out",
        tmp_path,
    )
    assert "ours_mwm" in stdout and "ours_mwm-cls" in stdout
    assert (tmp_path / "runs" / "mwm-cls_metaworld_reach_seed0" / "result.json").exists()
    assert (tmp_path / "curves.png").exists()


def test_shrink_variants_follow_the_preset_they_change(monkeypatch):
    import pathlib

    monkeypatch.syspath_prepend(str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
    import ablations

    # The feature loss weighted as if summed over the paper's 256 channels: x2 at small, unchanged at paper size.
    assert ablations.variant_overrides("mwm-feature-256", "small", {}) == {"reconstruction_scale": 2.0}
    assert ablations.variant_overrides("mwm-feature-256", "metaworld", {}) == {"reconstruction_scale": 1.0}
    assert ablations.variant_overrides("mwm-feature-256", "small", {"ae_width": 64}) == {
        "reconstruction_scale": 4.0,
        "ae_width": 64,
    }
    assert ablations.variant_overrides("mwm-ae-batch-x4", "small", {}) == {"ae_batch_size": 512}
    assert ablations.variant_overrides("mwm-reward-x10", "small", {}) == {"reward_scale": 10.0}
    assert ablations.variant_overrides("mwm-reward-gaussian", "small", {}) == {"reward_dist": "gaussian"}
    # The paper's AE-only start: a change at small, the preset's own values at paper size.
    from sb3_mwm.common.config import get_config

    paper = get_config("metaworld")
    initial = ablations.variant_overrides("mwm-ae-init-paper", "small", {})
    assert initial == {"ae_init_updates": paper.ae_init_updates, "ae_warmup": paper.ae_warmup}
    assert get_config("small").ae_init_updates < paper.ae_init_updates
    # The paper's ratios at small's sizes: AE frames per world-model frame near the paper's 1 024 / 2 500, the
    # feature term weighted as if over 256 channels, a longer AE-only start; at the paper's sizes, no change.
    small = get_config("small", **ablations.variant_overrides("mwm-paper-ratios", "small", {}))
    ratio = small.ae_batch_size / (small.batch_size * small.batch_length)
    assert 0.35 <= ratio <= 0.5 and small.ae_batch_size % 32 == 0
    assert small.reconstruction_scale * small.ae_width == 256
    assert small.ae_init_updates >= 4000 and small.ae_warmup == small.ae_init_updates // 2
    at_paper = get_config("metaworld", **ablations.variant_overrides("mwm-paper-ratios", "metaworld", {}))
    assert at_paper == paper
    # --config wins over a variant's own change.
    assert ablations.variant_overrides("mwm-cls", "small", {"wm_input": "all"}) == {"wm_input": "all"}
    with pytest.raises(TypeError, match="Unknown MWM option"):
        ablations.variant_overrides("mwm-feature-256", "small", {"no_such_option": 1})
    with pytest.raises(TypeError, match="Unknown MWM option"):  # fixed variants too, before any run starts
        ablations.variant_overrides("mwm", "small", {"no_such_option": 1})
    with pytest.raises(ValueError, match="mask_ratio must be in"):
        ablations.variant_overrides("mwm-cls", "small", {"mask_ratio": 1.5})


def test_ae_size_axis_spans_small_to_the_papers_autoencoder(monkeypatch):
    """mwm-ae-<width>x<depth>: ``small``'s AE at 128x2, the paper's at 256x4, the stem at width/8, /4, /2 between."""
    import pathlib

    monkeypatch.syspath_prepend(str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
    import ablations

    fields = ("stem_channels", "ae_width", "ae_depth", "ae_decoder_width", "ae_decoder_depth")
    small, paper = get_config("small"), get_config("metaworld")
    resized = {
        size: get_config("small", **ablations.variant_overrides(f"mwm-ae-{size}", "small", {}))
        for size in ("128x2", "192x4", "256x4")
    }
    assert all(getattr(resized["128x2"], f) == getattr(small, f) for f in fields)
    assert all(getattr(resized["256x4"], f) == getattr(paper, f) for f in fields)
    assert tuple(resized["192x4"].stem_channels) == (24, 48, 96) and resized["192x4"].ae_decoder_depth == 3
    assert (resized["192x4"].wm_width, resized["192x4"].deter) == (small.wm_width, small.deter)  # the AE alone
    assert ablations.variant_overrides("mwm-ae-frames", "small", {}) == {"ae_batch_from": "frames"}
    MWMPolicy(OBS_SPACE, ACTION_SPACE, config=tiny_config(**ablations.ae_size(64, 2)))  # builds at any width
    # Each AE width has its DreamerV2 widened alike: small's 24 at 128, the paper's 48 at 256.
    assert ablations.cnn_width_for(small.ae_width) == small.cnn_depth
    assert ablations.cnn_width_for(paper.ae_width) == paper.cnn_depth
    widened = get_config("small", **ablations.variant_overrides("dreamerv2-cnn-36", "small", {}))
    assert ablations.VARIANTS["dreamerv2-cnn-36"][0] == "dreamerv2" and widened.cnn_depth == 36
    assert (widened.deter, widened.units) == (small.deter, small.units)  # the CNN alone
