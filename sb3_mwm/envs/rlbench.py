"""RLBench tasks under the MWM paper's protocol (needs CoppeliaSim, PyRep and RLBench).

CoppeliaSim is not on PyPI: install CoppeliaSim 4.1, set ``COPPELIASIM_ROOT``, then
``pip install git+https://github.com/stepjam/PyRep.git git+https://github.com/stepjam/RLBench.git``.
Without them, constructing an env raises ``gymnasium.error.DependencyNotInstalled`` saying so.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

RLBENCH_TASKS = {"ReachTarget": "reach_target", "PushButton": "push_button"}

INSTALL_HINT = (
    "RLBench envs need CoppeliaSim 4.1 (not on PyPI: download it, set COPPELIASIM_ROOT, "
    "LD_LIBRARY_PATH and QT_QPA_PLATFORM_PLUGIN_PATH to it), then "
    "`pip install git+https://github.com/stepjam/PyRep.git git+https://github.com/stepjam/RLBench.git`."
)


def push_button_shaped_reward(gripper_position, button_position, press_amount) -> float:
    """The paper's shaped Push Button reward (appendix F), in the style of Reach Target's.

    Reach Target's shaped reward is the negative gripper-to-target distance; Push Button adds how far
    the button is pressed: ``-||gripper - button||_2 + press_amount``.
    """
    distance = np.linalg.norm(np.asarray(gripper_position, np.float64) - np.asarray(button_position, np.float64))
    return float(-distance + float(press_amount))


def _import_rlbench():
    try:
        from rlbench.action_modes.action_mode import MoveArmThenGripper
        from rlbench.action_modes.arm_action_modes import JointPosition
        from rlbench.action_modes.gripper_action_modes import Discrete
        from rlbench.environment import Environment
        from rlbench.observation_config import ObservationConfig
        from rlbench.tasks import PushButton, ReachTarget
    except (ImportError, OSError) as error:  # OSError: PyRep present but CoppeliaSim libraries missing
        raise gym.error.DependencyNotInstalled(INSTALL_HINT) from error
    return {
        "MoveArmThenGripper": MoveArmThenGripper,
        "JointPosition": JointPosition,
        "Discrete": Discrete,
        "Environment": Environment,
        "ObservationConfig": ObservationConfig,
        "reach_target": ReachTarget,
        "push_button": PushButton,
    }


class RLBenchEnv(gym.Env):
    """An RLBench task from the front RGB camera with delta-joint-position actions.

    Actions are 7 joint-position deltas in [-1, 1] (scaled by ``joint_delta_scale`` radians) and a
    gripper command (open when > 0). 200 policy steps per episode, action repeat 2, early termination
    on task success (``terminated=True``, which the discount head learns), shaped rewards.

    :param task: ``"reach_target"`` or ``"push_button"``.
    :param action_repeat: simulator steps per policy step.
    :param episode_length: policy steps per episode.
    :param size: front camera (height, width).
    :param joint_delta_scale: radians per unit action.
    :param headless: run CoppeliaSim without a window.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        task: str = "reach_target",
        action_repeat: int = 2,
        episode_length: int = 200,
        size: tuple[int, int] = (64, 64),
        joint_delta_scale: float = 0.05,
        headless: bool = True,
        render_mode: str | None = "rgb_array",
    ):
        if task not in RLBENCH_TASKS.values():
            raise ValueError(f"Unknown RLBench task {task!r}; known: {sorted(RLBENCH_TASKS.values())}")
        api = _import_rlbench()
        self.task_name = task
        self.action_repeat = action_repeat
        self.episode_length = episode_length
        self.size = tuple(size)
        self.joint_delta_scale = joint_delta_scale
        self.render_mode = render_mode
        obs_config = api["ObservationConfig"]()
        obs_config.set_all(False)
        obs_config.front_camera.rgb = True
        obs_config.front_camera.image_size = self.size
        if task == "push_button":
            obs_config.gripper_pose = True
        action_mode = api["MoveArmThenGripper"](
            arm_action_mode=api["JointPosition"](absolute_mode=False), gripper_action_mode=api["Discrete"]()
        )
        self._rlbench = api["Environment"](
            action_mode, obs_config=obs_config, headless=headless, shaped_rewards=task == "reach_target"
        )
        self._rlbench.launch()
        self._task = self._rlbench.get_task(api[task])
        self.observation_space = spaces.Box(0, 255, (*self.size, 3), dtype=np.uint8)
        self.action_space = spaces.Box(-1.0, 1.0, (8,), dtype=np.float32)
        self._frame: np.ndarray | None = None
        self._step = 0

    def _reward(self, observation, reward: float) -> float:
        if self.task_name != "push_button":
            return float(reward)
        task = self._task._task
        # PushButton keeps the button's joint and its pressed-down range; the press magnitude is how
        # far the joint has moved towards the press.
        press = abs(float(task.target_button_joint.get_joint_position()))
        return push_button_shaped_reward(observation.gripper_pose[:3], task.target_button.get_position(), press)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            np.random.seed(seed)  # noqa: NPY002 - RLBench samples task variations from numpy's global generator
        _, observation = self._task.reset()
        self._step = 0
        self._frame = np.asarray(observation.front_rgb, dtype=np.uint8)
        return self._frame, {"success": False}

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        command = np.concatenate([action[:7] * self.joint_delta_scale, [float(action[7] > 0)]])
        total_reward, terminated, success = 0.0, False, False
        for _ in range(self.action_repeat):
            observation, reward, terminated = self._task.step(command)
            total_reward += self._reward(observation, reward)
            success, _ = self._task._task.success()
            if terminated:
                break
        self._step += 1
        truncated = not terminated and self._step >= self.episode_length
        self._frame = np.asarray(observation.front_rgb, dtype=np.uint8)
        info = {"success": bool(success)}
        if terminated or truncated:
            info["is_success"] = bool(success)
        return self._frame, total_reward, bool(terminated), truncated, info

    def render(self):
        """The current front camera frame."""
        return None if self._frame is None else self._frame.copy()

    def close(self):
        rlbench = getattr(self, "_rlbench", None)
        if rlbench is not None:
            rlbench.shutdown()
            self._rlbench = None
