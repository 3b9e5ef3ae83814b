"""Small builders shared by the tests."""

import os

import numpy as np
import torch
from gymnasium import spaces

from sb3_mwm.common.config import get_config

OBS_SPACE = spaces.Box(0, 255, (3, 64, 64), np.uint8)
ACTION_SPACE = spaces.Box(-1, 1, (4,), np.float32)
# Where the device-aware tests (tests/test_precision.py) build their policies: benchmarks/gpu_check.py
# sets it to run them on a GPU; CI leaves the CPU.
TEST_DEVICE = torch.device(os.environ.get("SB3_MWM_TEST_DEVICE", "cpu"))


def tiny_config(**overrides):
    return get_config("tiny", **overrides)


def random_batch(batch=3, length=5, action_dim=4, seed=0, device="cpu"):
    generator = torch.Generator().manual_seed(seed)
    data = {
        "observation": torch.randint(0, 256, (batch, length, 3, 64, 64), dtype=torch.uint8, generator=generator),
        "action": torch.rand(batch, length, action_dim, generator=generator) * 2 - 1,
        "reward": torch.rand(batch, length, generator=generator),
        "is_first": torch.zeros(batch, length),
        "is_terminal": torch.zeros(batch, length),
    }
    data["is_first"][:, 0] = 1
    return {key: value.to(device) for key, value in data.items()}


def deterministic_actions(model, steps=5, seed=3):
    """A model's deterministic actions along ``steps`` steps of the pixel point mass, its state carried."""
    from tests.pointmass import PixelPointMass

    env = PixelPointMass(episode_length=20)
    obs, _ = env.reset(seed=seed)
    # No torch seeding: deterministic=True takes the posterior's and the actor's modes, so actions repeat as they are.
    state, actions = None, []
    for t in range(steps):
        action, state = model.predict(obs, state=state, episode_start=np.array([t == 0]), deterministic=True)
        actions.append(action.tolist())
        obs, *_ = env.step(action)
    return actions
