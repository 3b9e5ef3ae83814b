"""The paper's environments: ids, spaces, seeding, action repeat, episode ends, success, frames."""

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_checker import check_env

import sb3_mwm  # noqa: F401  (registers the ids)
from sb3_mwm.envs import METAWORLD_BUDGETS, METAWORLD_TASKS, registered_ids, suite_of
from sb3_mwm.envs.metaworld import MetaWorldEnv, camel_to_task, env_id
from sb3_mwm.envs.rlbench import push_button_shaped_reward


def test_all_ids_registered():
    ids = registered_ids()
    assert len(ids["metaworld"]) == 50 == len(METAWORLD_TASKS)
    for expected in ["MetaWorldPush-v2", "MetaWorldButtonPressTopdownWall-v2", "MetaWorldPegInsertSide-v2"]:
        assert expected in gym.registry
    for expected in ["DMCWalkerWalk-v0", "DMCCupCatch-v0", "DMCQuadrupedRun-v0", "DMCAcrobotSwingup-v0"]:
        assert expected in gym.registry
    assert "RLBenchReachTarget-v0" in gym.registry and "RLBenchPushButton-v0" in gym.registry
    assert suite_of("MetaWorldPush-v2") == "metaworld" and suite_of("CartPole-v1") is None
    assert all(camel_to_task(i[len("MetaWorld") : -3]) in METAWORLD_BUDGETS for i in ids["metaworld"])


def test_budget_groups_match_the_paper():
    counts = {b: sum(v == b for v in METAWORLD_BUDGETS.values()) for b in set(METAWORLD_BUDGETS.values())}
    assert counts == {500_000: 28, 1_000_000: 11, 2_000_000: 6, 3_000_000: 5}


def test_unknown_task_is_a_clear_error():
    with pytest.raises(ValueError, match="Did you mean: push"):
        MetaWorldEnv("pushh")
    with pytest.raises(gym.error.Error, match="MetaWorldPushh"):
        gym.make("MetaWorldPushh-v2")


@pytest.fixture(scope="module")
def push():
    env = gym.make("MetaWorldPush-v2", fast_render=True)
    yield env
    env.close()


def test_metaworld_spaces(push):
    assert push.observation_space == gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
    assert push.action_space == gym.spaces.Box(-1, 1, (4,), np.float32)
    obs, info = push.reset(seed=0)
    assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8 and info["success"] is False
    obs, reward, terminated, truncated, info = push.step(push.action_space.sample())
    assert obs.dtype == np.uint8 and isinstance(reward, float) and not terminated and not truncated
    assert "success" in info and "is_success" not in info


def test_metaworld_seed_reproduces_first_frame_and_goal(push):
    first, info_a = push.reset(seed=3)
    again, info_b = push.reset(seed=3)
    other, info_c = push.reset(seed=4)
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(info_a["state"], info_b["state"])
    # Object and goal are re-randomised: a different seed moves them (state[36:39] is the goal).
    assert not np.allclose(info_a["state"][36:39], info_c["state"][36:39])
    assert np.abs(first.astype(int) - other.astype(int)).max() > 0


def test_metaworld_action_repeat_episode_length_and_success(push):
    push.reset(seed=0)
    inner = push.unwrapped._env
    steps, truncated, terminated = 0, False, False
    while not (truncated or terminated):
        _, _, terminated, truncated, info = push.step(np.zeros(4, np.float32))
        steps += 1
        assert inner.curr_path_length == 2 * steps  # action repeat 2
        assert (steps == 250) == ("is_success" in info)
    assert steps == 250 and truncated and not terminated
    assert info["is_success"] is False  # a zero action never pushes the puck to the goal
    with pytest.raises(RuntimeError, match="reset"):
        push.step(np.zeros(4, np.float32))


def test_metaworld_is_success_means_success_at_any_step(push):
    env = push.unwrapped
    env.reset(seed=0)
    # Drive the underlying task's success flag on one step only: the episode must still count it.
    original = env._env.evaluate_state
    calls = {"n": 0}

    def evaluate_state(obs, action):
        reward, info = original(obs, action)
        calls["n"] += 1
        return reward, {**info, "success": float(calls["n"] == 21)}  # the first repeat of step 11

    env._env.evaluate_state = evaluate_state
    try:
        successes = []
        for _ in range(250):
            _, _, _, truncated, info = env.step(np.zeros(4, np.float32))
            successes.append(info["success"])
    finally:
        env._env.evaluate_state = original
    assert successes.index(True) == 10 and sum(successes) == 1  # OR over the two repeats of step 11
    assert truncated and info["is_success"] is True


def test_metaworld_frames_upright_and_camera(push):
    env = push.unwrapped
    obs, _ = env.reset(seed=0)
    # The moved corner2 is Meta-World 3.1.1's corner4: identical frames.
    import mujoco

    renderer = mujoco.Renderer(env._env.model, 64, 64)
    renderer.update_scene(env._env.data, camera="corner4")
    corner4 = np.flipud(renderer.render())
    renderer.close()
    np.testing.assert_array_equal(obs, corner4)
    # Upright: the wooden table top fills the lower part of the view, the grey floor the top rows.
    pixels = obs.astype(int)
    wood = (pixels[..., 0] > pixels[..., 2] + 25) & (pixels[..., 1] > pixels[..., 2] + 5)
    wood &= pixels[..., 1] > 0.45 * pixels[..., 0]  # brown, not the robot's red
    assert wood[40:].mean() > 0.3 and wood[:12].mean() < 0.05


def test_all_fifty_metaworld_tasks_construct_reset_and_step():
    for task in METAWORLD_TASKS:
        env = gym.make(env_id(task), fast_render=True)
        obs, _ = env.reset(seed=1)
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert obs.shape == (64, 64, 3) and np.isfinite(reward) and "success" in info, task
        env.close()


def test_all_dmc_tasks_construct_reset_and_step():
    for name in registered_ids()["dmc"]:
        env = gym.make(name, fast_render=True)
        obs, _ = env.reset(seed=0)
        obs, reward, _, _, _ = env.step(env.action_space.sample())
        assert obs.shape == (64, 64, 3) and np.isfinite(reward), name
        env.close()


def test_check_env_passes():
    for name in ["MetaWorldReach-v2", "DMCWalkerWalk-v0"]:
        env = gym.make(name, fast_render=True)
        check_env(env.unwrapped, skip_render_check=False)
        env.close()


def test_dmc_protocol():
    env = gym.make("DMCCartpoleSwingup-v0", fast_render=True)
    assert env.observation_space.shape == (64, 64, 3) and env.action_space.dtype == np.float32
    first, _ = env.reset(seed=5)
    again, _ = env.reset(seed=5)
    np.testing.assert_array_equal(first, again)
    steps, truncated = 0, False
    while not truncated:
        _, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        assert not terminated and 0.0 <= reward <= 2.0  # two repeats of a reward in [0, 1]
        steps += 1
    assert steps == 500  # 1 000 env steps with action repeat 2
    env.close()


def test_render_size_for_videos():
    env = gym.make("MetaWorldReach-v2", fast_render=True, render_size=(128, 128))
    obs, _ = env.reset(seed=0)
    assert obs.shape == (64, 64, 3) and env.render().shape == (128, 128, 3)
    env.close()


def test_rlbench_without_coppeliasim_names_what_to_install():
    with pytest.raises(gym.error.DependencyNotInstalled, match="CoppeliaSim"):
        gym.make("RLBenchReachTarget-v0")


def test_push_button_shaped_reward():
    assert push_button_shaped_reward([0, 0, 0], [0.3, 0.4, 0], 0.0) == pytest.approx(-0.5)
    assert push_button_shaped_reward([0.3, 0.4, 0], [0.3, 0.4, 0], 0.02) == pytest.approx(0.02)
    far = push_button_shaped_reward([1, 0, 0], [0, 0, 0], 0.0)
    near = push_button_shaped_reward([0.1, 0, 0], [0, 0, 0], 0.0)
    assert near > far


def test_close_releases_gl_without_errors_at_exit():
    code = (
        "import gymnasium as gym, sb3_mwm\n"
        "for name in ['MetaWorldReach-v2', 'DMCWalkerWalk-v0']:\n"
        "    env = gym.make(name); env.reset(seed=0); env.close(); env.close()\n"
        "env = gym.make('MetaWorldReach-v2'); env.reset(seed=0)  # left open on purpose\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    errors = [line for line in result.stderr.splitlines() if "Error" in line or "Exception" in line]
    assert not errors, result.stderr
