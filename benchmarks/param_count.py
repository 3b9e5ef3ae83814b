"""Print the parameter count of each component at the paper's sizes (4-d Meta-World actions).

python benchmarks/param_count.py [--preset metaworld] [--action-dim 4]
"""

from __future__ import annotations

import argparse

import numpy as np
from gymnasium import spaces

from sb3_mwm import ALGORITHMS
from sb3_mwm.benchmarking import algorithm_policy
from sb3_mwm.common.utils import format_parameter_counts, parameter_counts


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="metaworld")
    parser.add_argument("--action-dim", type=int, default=4)
    args = parser.parse_args(argv)
    observation_space = spaces.Box(0, 255, (3, 64, 64), np.uint8)
    action_space = spaces.Box(-1, 1, (args.action_dim,), np.float32)
    for name in ALGORITHMS:
        policy = algorithm_policy(name, observation_space, action_space, args.preset)
        print(f"{name} ({args.preset} preset, {args.action_dim}-d actions)")
        print(format_parameter_counts(parameter_counts(policy)))


if __name__ == "__main__":
    main()
