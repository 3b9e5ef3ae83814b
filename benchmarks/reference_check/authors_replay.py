"""The authors' replay on a synthetic stream of episodes: which steps their world model and AE batches hold.

Runs in the TensorFlow venv (the authors' ``common`` imports TensorFlow), from ``replay_check.py``:

    AUTHORS_SRC=<clone of younggyoseo/MWM>/mwm .venv-tf/bin/python benchmarks/reference_check/authors_replay.py \\
        SPEC.json OUT.npz

``SPEC.json``: ``episodes`` (how many), ``length`` (steps an episode, its reset step included), ``windows``
(how many world-model sequences and AE chunks to draw), the world-model and AE batch shapes (the authors'
``dataset`` and ``mae_dataset``) and ``seed``. Each step's reward is ``1000 * episode + step``, so that a sampled
chunk says where each of its steps came from. The episodes go in through ``add_step`` as the authors' driver
adds them, the last one left unfinished. Writes the decoded (episode, step) of every drawn step and the
``is_first`` flags.
"""

from __future__ import annotations

import json
import os
import pathlib
import sys
import tempfile
import types

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
import numpy as np  # noqa: E402

sys.path.insert(0, os.environ.get("AUTHORS_SRC") or sys.exit("set AUTHORS_SRC to the folder of the authors' agent.py"))
for name in ("gym", "gym.spaces", "albumentations"):
    sys.modules.setdefault(name, types.ModuleType(name))
import tensorflow.keras.mixed_precision as _kmp  # noqa: E402

if not hasattr(_kmp, "experimental"):
    _kmp.experimental = _kmp
    sys.modules["tensorflow.keras.mixed_precision.experimental"] = _kmp
import common  # noqa: E402


def main() -> None:
    spec = json.loads(pathlib.Path(sys.argv[1]).read_text())
    np.random.seed(spec["seed"])  # noqa: NPY002  (the authors' replay draws from numpy's global generator)
    with tempfile.TemporaryDirectory() as folder:
        replay = common.Replay(pathlib.Path(folder), **spec["replay"])
        replay._random = np.random.RandomState(spec["seed"])
        for episode in range(spec["episodes"] + 1):  # the last one unfinished
            steps = spec["length"] if episode < spec["episodes"] else spec["length"] // 2
            for step in range(steps):
                replay.add_step(
                    {
                        "image": np.zeros((1, 1, 1), np.uint8),
                        "action": np.zeros(1, np.float32),
                        "reward": np.float32(1000 * episode + step),
                        "is_first": step == 0,
                        "is_last": step == spec["length"] - 1,
                        "is_terminal": False,
                    }
                )
        out = {}
        for name in ("dataset", "mae_dataset"):
            chunks = replay._generate_chunks(spec[name]["length"])
            drawn = [next(chunks) for _ in range(spec["windows"])]  # a batch: `batch` consecutive chunks
            reward = np.stack([c["reward"] for c in drawn]).astype(np.int64)
            out[f"{name}/episode"], out[f"{name}/step"] = reward // 1000, reward % 1000
            out[f"{name}/is_first"] = np.stack([c["is_first"] for c in drawn])
    np.savez_compressed(sys.argv[2], **out)
    print(f"wrote {sys.argv[2]}")


if __name__ == "__main__":
    main()
