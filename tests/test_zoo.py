"""SB3 users' tools: deterministic actions that repeat across processes, rl-zoo3's train / enjoy with our
entry point and hyperparameter files, and the Hugging Face Hub package (upload refused offline)."""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_mwm import MWM
from tests.helpers import deterministic_actions
from tests.pointmass import PixelPointMass

ROOT = pathlib.Path(__file__).resolve().parents[1]
ENV = {**os.environ, "MUJOCO_GL": "egl", "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}

LOAD_AND_ACT = """
import json, sys
import torch
torch.set_num_threads(1)
from sb3_mwm import MWM
from tests.helpers import deterministic_actions
from tests.test_zoo import evaluate
model = MWM.load(sys.argv[1])
print(json.dumps({"actions": deterministic_actions(model, steps=8), "return": evaluate(model)}))
"""


def evaluate(model) -> float:
    """``evaluate_policy(deterministic=True)`` over two episodes of a pixel point mass seeded 0."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    env = DummyVecEnv([lambda: PixelPointMass(episode_length=20)])
    env.seed(0)
    mean_return, _ = evaluate_policy(model, env, n_eval_episodes=2, deterministic=True, warn=False)
    return float(mean_return)


def test_deterministic_actions_repeat_after_loading_in_a_new_process(tmp_path):
    import torch

    torch.set_num_threads(1)
    model = MWM(PixelPointMass(episode_length=20), preset="tiny", seed=0, learning_starts=60, ae_init_updates=3)
    model.learn(120)
    actions = deterministic_actions(model, steps=8)
    # In one process, twice, with no seeding: the same actions along the carried state.
    torch.manual_seed(123)
    assert deterministic_actions(model, steps=8) == actions
    first = evaluate(model)
    torch.manual_seed(7)
    assert evaluate(model) == first
    model.save(tmp_path / "model")
    out = subprocess.run(
        [sys.executable, "-c", LOAD_AND_ACT, str(tmp_path / "model.zip")],
        capture_output=True,
        text=True,
        env=ENV,
        cwd=ROOT,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    loaded = json.loads(out.stdout.strip().splitlines()[-1])
    assert loaded["actions"] == actions and loaded["return"] == first


def test_shipped_zoo_hyperparams_cover_every_id_and_match_their_generator():
    yaml = pytest.importorskip("yaml")
    from sb3_mwm.envs import registered_ids
    from sb3_mwm.zoo import HYPERPARAMS_DIR, hyperparams_yaml

    for algo, policy in (("mwm", "MWMPolicy"), ("dreamerv2", "DreamerV2Policy")):
        text = (HYPERPARAMS_DIR / f"{algo}.yml").read_text()
        assert text == hyperparams_yaml(algo), f"regenerate {algo}.yml with sb3_mwm.zoo.hyperparams_yaml"
        entries = yaml.safe_load(text)
        assert set(entries) == set(registered_ids()["metaworld"] + registered_ids()["dmc"])
        push = entries["MetaWorldPush-v2"]
        assert push["policy"] == policy and push["n_timesteps"] == 1_000_000 and push["preset"] == "metaworld"
        assert "is_success" in push["monitor_kwargs"] and entries["DMCWalkerWalk-v0"]["preset"] == "dmc"


def readme_zoo_commands() -> list[list[str]]:
    """The README's ``python -m sb3_mwm.zoo`` commands, split as a shell would."""
    import shlex

    from tests.test_readme import shell_commands

    return [shlex.split(c) for c in shell_commands() if c.startswith("python -m sb3_mwm.zoo ")]


def _zoo(tmp_path, words: list[str], timeout=600):
    assert words[:3] == ["python", "-m", "sb3_mwm.zoo"]
    return subprocess.run(
        [sys.executable, *words[1:]], capture_output=True, text=True, env=ENV, cwd=tmp_path, timeout=timeout
    )


def test_readme_zoo_commands_train_enjoy_record_and_package_for_the_hub(tmp_path, monkeypatch):
    commands = readme_zoo_commands()
    assert [words[3] for words in commands] == ["train", "enjoy", "record_video", "push_to_hub"]
    train, enjoy, record, hub = (_zoo(tmp_path, words) for words in commands)
    assert train.returncode == 0, train.stdout[-3000:] + train.stderr[-3000:]
    run = tmp_path / "logs" / "mwm" / "MetaWorldReach-v2_1"
    assert (run / "MetaWorldReach-v2.zip").exists() and (run / "0.monitor.csv").exists()
    config = (run / "MetaWorldReach-v2" / "config.yml").read_text()
    assert "MWMPolicy" in config and "tiny" in config and "is_success" in config  # our yml, with -params
    assert "is_success" in (run / "0.monitor.csv").read_text().splitlines()[1]
    assert enjoy.returncode == 0 and "Episode Reward" in enjoy.stdout, enjoy.stdout[-2000:] + enjoy.stderr[-2000:]
    assert record.returncode == 0 and list((run / "videos").glob("*.mp4")), record.stderr[-2000:]
    # The Hub: everything on disk, then the upload refused without network, clearly.
    assert hub.returncode != 0 and "The package is complete in hub/mwm-reach" in hub.stderr, hub.stderr[-2000:]
    folder = tmp_path / "hub" / "mwm-reach"
    card = (folder / "README.md").read_text()
    assert "sb3-mwm" in card and "Preset: `tiny`" in card and "Masked World Models" in card and "2206.14244" in card
    assert json.loads((folder / "results.json").read_text())["n_eval_episodes"] == 10
    assert (folder / "replay.mp4").stat().st_size > 1000
    import zipfile

    with zipfile.ZipFile(folder / "mwm-MetaWorldReach-v2.zip") as archive:
        assert "policy.pth" in archive.namelist() and not any("replay" in n for n in archive.namelist())
    # The README's load_from_hub + MWM.load (the download itself stubbed: no network here).
    import huggingface_hub

    from sb3_mwm.hub import load_from_hub

    calls = []

    def fake_download(repo_id, filename, **kwargs):
        calls.append((repo_id, filename))
        return str(folder / filename)

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", fake_download)
    monkeypatch.setenv("TRUST_REMOTE_CODE", "True")
    path = load_from_hub("you/mwm-reach", "mwm-MetaWorldReach-v2.zip")
    model = MWM.load(path)
    assert calls == [("you/mwm-reach", "mwm-MetaWorldReach-v2.zip")] and model.config.preset == "tiny"
    assert model.predict(np.zeros((64, 64, 3), np.uint8), deterministic=True)[0].shape == (4,)


def test_hub_upload_without_network_names_the_folder(tmp_path, monkeypatch):
    from sb3_mwm.hub import HubUploadError, upload

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    (tmp_path / "README.md").write_text("card")
    with pytest.raises(HubUploadError, match=f"complete in {tmp_path}"):
        upload(tmp_path, "someone/repo")
