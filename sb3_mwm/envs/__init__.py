"""The paper's pixel environments, registered with Gymnasium on ``import sb3_mwm``.

- ``MetaWorld<Task>-v2``: the 50 Meta-World tasks (v3 physics, the paper's v2 protocol).
- ``DMC<Domain><Task>-v0``: DeepMind Control Suite pixel tasks.
- ``RLBenchReachTarget-v0``, ``RLBenchPushButton-v0``: need CoppeliaSim.

Every id takes ``fast_render=True`` (no shadows or multisampling) through ``gym.make``.
"""

from __future__ import annotations

import gymnasium as gym

from sb3_mwm.envs.dmc import DMC_TASKS, DMCEnv
from sb3_mwm.envs.metaworld import METAWORLD_BUDGETS, METAWORLD_TASKS, MetaWorldEnv
from sb3_mwm.envs.metaworld import env_id as metaworld_env_id
from sb3_mwm.envs.rlbench import RLBENCH_TASKS, RLBenchEnv, push_button_shaped_reward

__all__ = [
    "DMCEnv",
    "DMC_TASKS",
    "METAWORLD_BUDGETS",
    "METAWORLD_TASKS",
    "MetaWorldEnv",
    "RLBENCH_TASKS",
    "RLBenchEnv",
    "metaworld_env_id",
    "push_button_shaped_reward",
    "registered_ids",
    "suite_of",
]


def registered_ids() -> dict[str, list[str]]:
    """Every id this package registers, by suite."""
    return {
        "metaworld": [metaworld_env_id(task) for task in METAWORLD_TASKS],
        "dmc": [f"DMC{name}-v0" for name in DMC_TASKS],
        "rlbench": [f"RLBench{name}-v0" for name in RLBENCH_TASKS],
    }


def suite_of(env_id: str) -> str | None:
    """``"metaworld"``, ``"dmc"`` or ``"rlbench"`` for one of our ids, else ``None``."""
    for suite, ids in registered_ids().items():
        if env_id in ids:
            return suite
    return None


def register_envs() -> None:
    """Register every id with Gymnasium (idempotent)."""
    for task in METAWORLD_TASKS:
        _register(metaworld_env_id(task), "sb3_mwm.envs.metaworld:MetaWorldEnv", {"task": task})
    for name, (domain, task) in DMC_TASKS.items():
        _register(f"DMC{name}-v0", "sb3_mwm.envs.dmc:DMCEnv", {"domain": domain, "task": task})
    for name, task in RLBENCH_TASKS.items():
        _register(f"RLBench{name}-v0", "sb3_mwm.envs.rlbench:RLBenchEnv", {"task": task})


def _register(env_id: str, entry_point: str, kwargs: dict) -> None:
    # The wrappers end episodes themselves (truncated=True): no extra TimeLimit or order enforcing,
    # and no passive env checker (it warns about things our envs do on purpose, e.g. info keys).
    if env_id not in gym.registry:
        gym.register(env_id, entry_point=entry_point, kwargs=kwargs, disable_env_checker=True, order_enforce=False)
