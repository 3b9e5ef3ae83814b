"""The authors' side of the reference check: their TensorFlow code, run on a fixed batch with injected draws.

Runs in a TensorFlow venv of its own (``benchmarks/reference_check/setup_tf.sh``), never in the project's:

    AUTHORS_SRC=<clone of younggyoseo/MWM>/mwm <tf venv>/bin/python benchmarks/reference_check/authors_side.py \\
        SPEC.json OUT.npz

``SPEC.json`` is written by ``benchmarks/reference_check/run.py`` from one of our configs: which code
(``"mwm"``: the MWM authors' ``younggyoseo/MWM``; ``"dreamerv2"``: ``danijar/dreamerv2``, the code the DreamerV2
baseline follows), its config overrides (``tf_config``), the batch shapes, the seeds and the iterations to
record; ``AUTHORS_SRC`` is the folder of that code's ``agent.py``. The authors' files are used as they are;
what TensorFlow 2.15 no longer has, or what only a stand-in needs, is patched at run time:

- ``gym`` and ``albumentations`` (imported by ``common/envs.py`` and ``common/replay.py``, unused in training):
  stand-in modules (``gym`` with a ``spaces.Box``);
- ``tensorflow.keras.mixed_precision.experimental`` (gone since Keras 2.11): an alias of the module;
- ``tf.optimizers.Adam``: Keras' legacy Adam, which is TensorFlow 2.6's;
- the three random draws (the AE's masking noise, the RSSM's categorical samples, the actor's truncated-normal
  samples) read from one numpy stream and are saved, so that our side can replay them: masking noise as the
  uniform draw itself, categorical samples by Gumbel-max over uniforms (the class drawn is saved), action
  samples by the inverse CDF (its uniform is saved).

Each training iteration is the authors' ``train_mae`` (MWM only), ``WorldModel.train`` and ``ActorCritic.train``, eager
(``run_functions_eagerly``, the authors' ``jit: False``), in float32. The npz holds the initial weights (by
module path), the batches, the draws, and for the recorded iterations every metric, the gradient of every
variable (before clipping), the weights after the iteration and the intermediate tensors (posterior and prior
logits, embeddings, imagined features, rewards, lambda-returns, weights).
"""

from __future__ import annotations

import json
import logging
import os
import pathlib
import sys
import types

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
logging.getLogger().setLevel("ERROR")
import numpy as np  # noqa: E402

SRC = os.environ.get("AUTHORS_SRC") or sys.exit("set AUTHORS_SRC to the folder of the authors' agent.py")
sys.path.insert(0, SRC)


class _Box:
    """A stand-in for ``gym.spaces.Box`` (shape, dtype, low, high)."""

    def __init__(self, low, high, shape=None, dtype=np.float32):
        self.dtype = np.dtype(dtype)
        self.shape = tuple(np.shape(low) if shape is None else shape)
        self.low = np.broadcast_to(np.asarray(low, self.dtype), self.shape)
        self.high = np.broadcast_to(np.asarray(high, self.dtype), self.shape)


gym = types.ModuleType("gym")
gym.spaces = types.ModuleType("gym.spaces")
gym.spaces.Box = _Box
sys.modules.setdefault("gym", gym)
sys.modules.setdefault("gym.spaces", gym.spaces)
sys.modules.setdefault("albumentations", types.ModuleType("albumentations"))

import tensorflow as tf  # noqa: E402
import tensorflow.keras.mixed_precision as _kmp  # noqa: E402

if not hasattr(_kmp, "experimental"):
    _exp = types.ModuleType("tensorflow.keras.mixed_precision.experimental")
    for _name in ("global_policy", "Policy", "LossScaleOptimizer"):
        setattr(_exp, _name, getattr(_kmp, _name))
    _exp.set_policy = _kmp.set_global_policy
    _kmp.experimental = _exp
    sys.modules["tensorflow.keras.mixed_precision.experimental"] = _exp
tf.optimizers.Adam = tf.keras.optimizers.legacy.Adam
tf.config.threading.set_intra_op_parallelism_threads(1)
tf.config.threading.set_inter_op_parallelism_threads(1)
tf.config.run_functions_eagerly(True)

import agent as agent_module  # noqa: E402
import common  # noqa: E402
import ruamel.yaml as yaml  # noqa: E402  (< 0.18: safe_load)
from tensorflow_probability import distributions as tfd  # noqa: E402


class Draws:
    """One numpy uniform stream for every random draw, each kept under its site's name in order."""

    def __init__(self, seed: int):
        self.rng = np.random.RandomState(seed)
        self.log: list[tuple[str, np.ndarray]] = []

    def uniform(self, shape, site: str, keep: bool = True):
        value = self.rng.uniform(size=[int(s) for s in shape]).astype(np.float32)
        if keep:
            self.log.append((site, value))
        return tf.constant(value)


DRAWS = Draws(0)


def _masking(self, x, mask_ratio, T):
    real = tf.random.uniform
    tf.random.uniform = lambda shape, *args, **kwargs: DRAWS.uniform(shape, "mask" if mask_ratio else "mask0")
    try:
        return _original_masking(self, x, mask_ratio, T)
    finally:
        tf.random.uniform = real


def _one_hot_sample(self, n, seed=None):
    logits = tf.cast(self._logits_parameter_no_checks(), tf.float32)
    u = tf.clip_by_value(DRAWS.uniform([n] + logits.shape.as_list(), "gumbel", keep=False), 1e-20, 1.0 - 1e-7)
    index = tf.argmax(logits[None] - tf.math.log(-tf.math.log(u)), -1)
    DRAWS.log.append(("onehot", index.numpy().astype(np.uint8)))  # the class drawn: what our side replays
    return tf.one_hot(index, logits.shape[-1], dtype=self.dtype)


def _truncated_normal_sample(self, n, seed=None):
    loc, scale, low, high = self._loc_scale_low_high()
    shape = tf.broadcast_static_shape(loc.shape, scale.shape).as_list()
    u = DRAWS.uniform([n] + shape, "trunc_normal")
    cdf = lambda z: 0.5 * tf.math.erfc(-z / np.sqrt(2.0))  # noqa: E731
    a, b = cdf((low - loc) / scale), cdf((high - loc) / scale)
    return tf.clip_by_value(loc + scale * tf.math.ndtri(a + u * (b - a)), low, high)


if hasattr(common, "MaskedViTEncoder"):  # MWM's code
    _original_masking = common.MaskedViTEncoder.random_tube_masking
    common.MaskedViTEncoder.random_tube_masking = _masking
tfd.OneHotCategorical._sample_n = _one_hot_sample
tfd.TruncatedNormal._sample_n = _truncated_normal_sample


def make_batch(batch: int, length: int, image: int, action_dim: int, seed: int) -> dict[str, np.ndarray]:
    """Random frames, rewards in [0, 10) and actions; every sequence starts an episode, the second one a
    second episode half-way (its action there zero, as the replay stores a reset)."""
    rng = np.random.RandomState(seed)
    is_first = np.zeros((batch, length), bool)
    is_first[:, 0] = True
    if batch > 1:
        is_first[1, length // 2] = True
    action = rng.uniform(-1, 1, (batch, length, action_dim)).astype(np.float32)
    action[is_first] = 0.0
    return {
        "image": rng.randint(0, 256, (batch, length, image, image, 3)).astype(np.uint8),
        "reward": rng.uniform(0, 10, (batch, length)).astype(np.float32),
        "is_first": is_first,
        "is_last": np.zeros((batch, length), bool),
        "is_terminal": np.zeros((batch, length), bool),
        "action": action,
    }


def named_variables(module, prefix: str) -> list[tuple[str, tf.Variable]]:
    """(module path, variable) in ``module.variables`` order: Keras' ``v.name`` repeats, the path does not."""
    skip = ("_trainable_weights", "_non_trainable_weights", "_self_tracked_trackables")
    paths: dict[int, tuple[bool, list[str]]] = {}
    for path, variable in module._flatten(predicate=lambda x: isinstance(x, tf.Variable), with_path=True):
        parts = [str(part) for part in path if part != "_modules"]
        good = not any(part in skip for part in parts)
        old = paths.get(id(variable))
        if old is None or (good and (not old[0] or len(parts) < len(old[1]))):
            paths[id(variable)] = (good, parts)
    return [(prefix + "/" + "/".join(paths[id(v)][1]), v) for v in module.variables]


def main() -> None:
    spec = json.loads(pathlib.Path(sys.argv[1]).read_text())
    out = pathlib.Path(sys.argv[2])
    DRAWS.rng = np.random.RandomState(spec["noise_seed"])
    tf.keras.utils.set_random_seed(spec["weights_seed"])  # Keras' initialisers draw their seeds from `random`

    mwm = spec["code"] == "mwm"
    configs = yaml.safe_load((pathlib.Path(SRC) / "configs.yaml").read_text())
    config = common.Config(configs["defaults"])
    config = (config.update(configs["metaworld"]) if mwm else config).update(spec["tf_config"])
    size, action_dim = config.render_size[0], spec["action_dim"]
    obs_space = {
        "image": _Box(0, 255, (size, size, 3), np.uint8),
        "reward": _Box(-np.inf, np.inf, (), np.float32),
        "is_first": _Box(0, 1, (), bool),
        "is_last": _Box(0, 1, (), bool),
        "is_terminal": _Box(0, 1, (), bool),
    }
    act_space = {"action": _Box(-np.ones(action_dim, np.float32), np.ones(action_dim, np.float32))}
    batch = make_batch(config.dataset.batch, config.dataset.length, size, action_dim, spec["batch_seed"])
    data = {k: tf.convert_to_tensor(v) for k, v in batch.items()}
    if mwm:
        mae_batch = make_batch(
            config.mae_dataset.batch, config.mae_dataset.length, size, action_dim, spec["batch_seed"] + 1
        )
        mae_data = {k: tf.convert_to_tensor(v) for k, v in mae_batch.items()}

    agent = agent_module.Agent(config, obs_space, act_space, common.Counter(0))
    wm, ac = agent.wm, agent._task_behavior
    # Build every variable with one forward pass (no update), then forget its draws.
    if mwm:
        wm.loss_mae(mae_data)
        _, _, outs, _ = wm.loss(data, ac.actor)
    else:
        _, _, outs, _ = wm.loss(data)
    seq = wm.imagine(ac.actor, outs["post"], data["is_terminal"], config.imag_horizon)
    ac.critic(seq["feat"])
    ac._target_critic(seq["feat"])
    DRAWS.log.clear()
    if mwm:
        networks = {"mae_encoder": wm.mae_encoder, "mae_decoder": wm.mae_decoder, "rssm": wm.rssm}
        networks |= {"wm_vit_encoder": wm.wm_vit_encoder, "wm_vit_decoder": wm.wm_vit_decoder}
    else:
        networks = {"encoder": wm.encoder, "rssm": wm.rssm}
    groups = {
        **networks,
        **{f"heads_{k}": v for k, v in wm.heads.items()},
        "actor": ac.actor,
        "critic": ac.critic,
        "target_critic": ac._target_critic,
    }
    named = [pair for prefix, module in groups.items() for pair in named_variables(module, prefix)]
    names = {id(v): n for n, v in named}
    assert len(names) == len(named), "two module paths for one variable"
    record: dict[str, np.ndarray] = {f"weights/init/{n}": v.numpy() for n, v in named}
    record.update({f"batch/{k}": v for k, v in batch.items()})
    if mwm:
        record.update({f"mae_batch/{k}": v for k, v in mae_batch.items()})

    # Capture each optimiser's gradients (before clipping) and the intermediate tensors of each update.
    captured: dict[str, np.ndarray] = {}
    original_call = common.Optimizer.__call__

    def optimizer_call(self, tape, loss, modules):
        gradient = tape.gradient

        def recorded(target, sources, *args, **kwargs):
            grads = gradient(target, sources, *args, **kwargs)
            for variable, grad in zip(sources, grads):
                if grad is not None:
                    captured[f"grads/{names[id(variable)]}"] = tf.convert_to_tensor(grad).numpy()
            return grads

        tape.gradient = recorded
        return original_call(self, tape, loss, modules)

    common.Optimizer.__call__ = optimizer_call
    original_loss, original_target = wm.loss, ac.target

    def loss(*args, **kwargs):
        model_loss, last, outs, metrics = original_loss(*args, **kwargs)
        captured.update(
            {
                "wm/embed": outs["embed"].numpy(),
                "wm/post_logits": outs["post"]["logit"].numpy(),
                "wm/prior_logits": outs["prior"]["logit"].numpy(),
                "wm/post_stoch": outs["post"]["stoch"].numpy(),
                "wm/deter": outs["post"]["deter"].numpy(),
                "wm/kl": outs["kl"].numpy(),
            }
        )
        return model_loss, last, outs, metrics

    def target(seq):
        value, metrics = original_target(seq)
        captured.update(
            {
                "ac/feat": seq["feat"].numpy(),
                "ac/action": seq["action"].numpy(),
                "ac/reward": tf.convert_to_tensor(seq["reward"]).numpy(),
                "ac/weight": seq["weight"].numpy(),
                "ac/target": value.numpy(),
            }
        )
        return value, metrics

    wm.loss, ac.target = loss, target

    for iteration in range(spec["iterations"]):
        captured.clear()
        metrics = {}
        if mwm:
            metrics.update({f"ae/{k}": float(v) for k, v in agent.train_mae(mae_data).items()})
        _, outs, mets = wm.train(data, ac.actor) if mwm else wm.train(data)
        metrics.update({f"wm/{k}": float(v) for k, v in mets.items()})
        reward = lambda seq: wm.heads["reward"](seq["feat"]).mode()  # noqa: E731  (as Agent.train)
        mets = ac.train(wm, outs["post"], data["is_terminal"], reward)
        metrics.update({f"ac/{k}": float(v) for k, v in mets.items()})
        metrics["ac/reward_magnitude"] = float((ac.ext_rewnorm if mwm else ac.rewnorm).mag.numpy())
        if iteration in spec["record"]:
            prefix = f"it{iteration}/"
            record.update({prefix + k: np.float64(v) for k, v in (("metric/" + k, v) for k, v in metrics.items())})
            record.update(
                {prefix + k: v for k, v in captured.items() if not k.startswith("grads/") or iteration in spec["grads"]}
            )
            record.update({prefix + f"weights/{n}": v.numpy() for n, v in named})
        print(f"iteration {iteration}: " + ", ".join(f"{k} {v:.6g}" for k, v in sorted(metrics.items())), flush=True)

    sites: dict[str, int] = {}
    for site, value in DRAWS.log:
        record[f"draws/{site}/{sites.get(site, 0):04d}"] = value
        sites[site] = sites.get(site, 0) + 1
    record["meta/spec"] = np.array(json.dumps(spec))
    record["meta/tf_version"] = np.array(tf.__version__)
    np.savez_compressed(out, **record)
    print(f"wrote {out}: {len(named)} variables, draws {sites}")


if __name__ == "__main__":
    main()
