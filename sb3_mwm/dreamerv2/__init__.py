"""The DreamerV2 baseline."""

from sb3_mwm.dreamerv2.dreamerv2 import DreamerV2
from sb3_mwm.dreamerv2.policies import DreamerV2Policy

__all__ = ["DreamerV2", "DreamerV2Policy"]
