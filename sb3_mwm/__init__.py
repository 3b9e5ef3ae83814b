"""sb3-mwm: Masked World Models (Seo et al., CoRL 2022) as a Stable-Baselines3 algorithm."""

from sb3_mwm.common.config import MWMConfig, get_config
from sb3_mwm.dreamerv2 import DreamerV2, DreamerV2Policy
from sb3_mwm.envs import register_envs
from sb3_mwm.loading import load_model
from sb3_mwm.mwm import MWM, MWMPolicy
from sb3_mwm.version import __version__

register_envs()

ALGORITHMS = {"mwm": MWM, "dreamerv2": DreamerV2}
"""The algorithms by the names the CLI, the benchmarks and rl-zoo3 use."""

__all__ = [
    "ALGORITHMS",
    "DreamerV2",
    "DreamerV2Policy",
    "MWM",
    "MWMConfig",
    "MWMPolicy",
    "__version__",
    "get_config",
    "load_model",
    "register_envs",
]
