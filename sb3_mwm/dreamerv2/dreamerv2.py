"""The DreamerV2 baseline, on the same code, envs and schedule as MWM."""

from __future__ import annotations

from typing import Any, ClassVar

from stable_baselines3.common.policies import BasePolicy

from sb3_mwm.common.algorithm import DreamerAlgorithm
from sb3_mwm.dreamerv2.policies import DreamerV2Policy

# DreamerV2's own settings where it differs from MWM, checked against danijar/dreamerv2 (configs.yaml, nets.py)
# and APV's Meta-World config (younggyoseo/apv, apv_finetuning/configs.yaml: the "DreamerV2 with larger
# networks" of Seo et al. that the MWM paper's baseline follows). docs/dreamerv2.md has the
# table with every field and where each was read. Everything else is MWM's.
DREAMERV2_OVERRIDES: dict[str, Any] = {
    "img_in_activation": True,  # ELU after the prior's input layer (nets.py img_step)
    "free_bits": 0.0,  # kl.free 0.0 (defaults; APV metaworld); dmc_vision has 1.0
    "free_bits_per_element": False,  # free_avg: True, max(mean KL, free)
    "reward_dist": "gaussian",  # reward_head dist: mse = Normal(out, 1)
    "reward_norm_momentum": None,  # reward_norm momentum 1.0: the magnitude never moves from 1
    "actor_std_form": "dreamerv2",  # trunc_normal: 2 sigmoid((x + init_std) / 2) + min_std, init_std 0
    "actor_lr": 8e-5,  # actor_opt lr (dmc_vision; APV defaults)
    "critic_lr": 8e-5,  # critic_opt lr (dmc_vision; APV defaults)
    "pretrain_updates": 100,  # pretrain (dmc_vision; APV defaults)
    "head_out_scale": 1.0,  # DistLayer's `out`: Keras' Glorot default (nets.py; no outscale)
    "critic_dist": "gaussian",  # critic dist: mse = Normal(out, 1), half the squared error
    "decay_kernels_only": False,  # Optimizer wd_pattern default '.*': every weight decays
}
# The tiny test preset raises every learning rate for short CI runs; there DreamerV2 keeps the preset's.
_PRESET_KEEPS = {"tiny": ("actor_lr", "critic_lr")}


class DreamerV2(DreamerAlgorithm):
    """DreamerV2 with the MWM paper's larger networks, as the paper's baseline.

    Paper: Hafner, Lillicrap, Norouzi, Ba, *Mastering Atari with Discrete World Models*, ICLR 2021,
    https://arxiv.org/abs/2010.02193; reference code https://github.com/danijar/dreamerv2. As in the
    MWM paper ("DreamerV2 with larger networks", after APV): RSSM 1 024/1 024, dense layers 4x512,
    and DreamerV2's own reward head, KL, actor std, learning rates and pretraining (``DREAMERV2_OVERRIDES``).
    A CNN encoder reads pixels (``/255 - 0.5``) into the RSSM and a transposed-CNN decoder
    reconstructs them, so pixels train the whole world model. The RSSM, reward head, actor-critic,
    replay and schedule are MWM's own code; there is no autoencoder phase.

    Takes the same arguments as :class:`~sb3_mwm.MWM` (``preset``, SB3's arguments and any config field).
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"DreamerV2Policy": DreamerV2Policy}
    default_policy: ClassVar[str] = "DreamerV2Policy"
    config_defaults: ClassVar[dict[str, Any]] = DREAMERV2_OVERRIDES
    policy: DreamerV2Policy

    @classmethod
    def preset_defaults(cls, preset: str) -> dict[str, Any]:
        """DreamerV2's settings over the preset's, except the learning rates the ``tiny`` test preset raises."""
        keep = _PRESET_KEEPS.get(preset, ())
        return {key: value for key, value in cls.config_defaults.items() if key not in keep}
