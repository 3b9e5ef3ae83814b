"""sb3-mwm: Masked World Models (Seo et al., CoRL 2022) as a Stable-Baselines3 algorithm."""

from sb3_mwm.envs import register_envs
from sb3_mwm.version import __version__

register_envs()

__all__ = ["__version__", "register_envs"]
