"""Load a saved model without knowing which algorithm trained it."""

from __future__ import annotations

import os
import pathlib


def load_model(path: str | os.PathLike, env=None, **kwargs):
    """Load the MWM or DreamerV2 model ``path`` holds (``.zip`` optional), checked against ``env`` if given.

    Raises ``FileNotFoundError`` where there is no such file, and ``ValueError`` where it holds neither
    algorithm's model or does not fit ``env``; ``kwargs`` go to the algorithm's ``load``.
    """
    from stable_baselines3.common.save_util import load_from_zip_file

    from sb3_mwm import ALGORITHMS

    file = pathlib.Path(path if str(path).endswith(".zip") else f"{path}.zip")
    if not file.exists():
        raise FileNotFoundError(f"No saved model at {file}")
    data, _, _ = load_from_zip_file(file, load_data=True, print_system_info=False)
    policy_name = getattr(data.get("policy_class"), "__name__", "")
    by_policy = {cls.policy_aliases[cls.default_policy].__name__: cls for cls in ALGORITHMS.values()}
    if policy_name not in by_policy:
        raise ValueError(f"{file} is not an MWM or DreamerV2 model (policy {policy_name or 'unknown'})")
    try:
        return by_policy[policy_name].load(file, env=env, **kwargs)
    except ValueError as error:  # SB3's space check: the model was trained on another kind of env
        raise ValueError(f"{file} does not fit this env: {error}") from error
