"""Masked World Models: the algorithm, its policy and its networks."""

from sb3_mwm.mwm.mwm import MWM
from sb3_mwm.mwm.policies import MWMPolicy

__all__ = ["MWM", "MWMPolicy"]
