"""The DreamerV2 baseline, on the same code, envs and schedule as MWM."""

from __future__ import annotations

from typing import Any, ClassVar

from stable_baselines3.common.policies import BasePolicy

from sb3_mwm.common.algorithm import DreamerAlgorithm
from sb3_mwm.dreamerv2.policies import DreamerV2Policy

# DreamerV2's own settings where it differs from MWM (SPEC §9): ELU after the prior's input layer,
# and 1 free nat on the batch-mean KL (dmc_vision). Everything else is shared with MWM.
DREAMERV2_OVERRIDES: dict[str, Any] = {"img_in_activation": True, "free_bits": 1.0, "free_bits_per_element": False}


class DreamerV2(DreamerAlgorithm):
    """DreamerV2 with the MWM paper's larger networks, as the paper's baseline.

    Paper: Hafner, Lillicrap, Norouzi, Ba, *Mastering Atari with Discrete World Models*, ICLR 2021,
    https://arxiv.org/abs/2010.02193; reference code https://github.com/danijar/dreamerv2. As in the
    MWM paper ("DreamerV2 with larger networks", after APV): RSSM 1 024/1 024, dense layers 4x512.
    A CNN encoder reads pixels (``/255 - 0.5``) into the RSSM and a transposed-CNN decoder
    reconstructs them, so pixels train the whole world model. The RSSM, reward head, actor-critic,
    replay and schedule are MWM's own code; there is no autoencoder phase.

    Takes the same arguments as :class:`~sb3_mwm.MWM` (``preset``, SB3's arguments and any config field).
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"DreamerV2Policy": DreamerV2Policy}
    default_policy: ClassVar[str] = "DreamerV2Policy"
    config_defaults: ClassVar[dict[str, Any]] = DREAMERV2_OVERRIDES
    policy: DreamerV2Policy
