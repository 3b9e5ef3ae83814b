"""Our side of the reference check: MWM's and DreamerV2's updates against the TensorFlow code they follow.

The authors' side (``benchmarks/reference_check/authors_side.py``, in a TensorFlow venv of its own) runs the
MWM authors' code (``younggyoseo/MWM``: ``train_mae``, ``WorldModel.train``, ``ActorCritic.train``) or
DreamerV2's (``danijar/dreamerv2``: ``WorldModel.train``, ``ActorCritic.train``) on a fixed batch with injected
random draws and saves the initial weights, the batches, the draws, and per recorded iteration every metric,
gradient, weight and intermediate tensor. Here a policy of the same sizes takes those weights
(:func:`load_authors_weights`), replays those draws (:func:`replayed_draws`), runs the same updates
(:func:`run_updates`) and every term is compared (:func:`compare`). ``benchmarks/reference_check/run.py``
drives both sides; ``tests/test_reference.py`` checks our side against a saved authors' record on every commit,
with no TensorFlow.

What cannot be matched by seeding two frameworks is injected, in each framework's own sampler: the AE's
masking noise (the uniform draw itself), the categorical latents (the class the authors' Gumbel-max drew,
which our inverse-CDF sampler draws from a uniform inside that class's interval) and the actor's samples (the
inverse CDF's uniform).
"""

from __future__ import annotations

import contextlib
import json
import math
import re
from collections.abc import Iterator

import numpy as np
import torch
from gymnasium import spaces

from sb3_mwm.common import behavior as behavior_module
from sb3_mwm.common import rssm as rssm_module
from sb3_mwm.common.config import MWMConfig, get_config
from sb3_mwm.common.distributions import TruncatedNormal
from sb3_mwm.common.policies import DreamerPolicy
from sb3_mwm.dreamerv2.dreamerv2 import DreamerV2
from sb3_mwm.dreamerv2.policies import DreamerV2Policy
from sb3_mwm.mwm.policies import MWMPolicy

ACTION_DIM = 4
"""Meta-World's action size."""
SIZES = {
    # Our ``tiny`` preset with the AE width its stem (8, 16, 32) needs in the authors' code (width / 8, / 4, / 2).
    "tiny": {"preset": "tiny", "overrides": {"ae_width": 64}, "batch": (4, 8), "ae_batch": (4, 8)},
    # ``small`` as it trains, on a batch a quarter its size (the same networks; the check's cost).
    "small": {"preset": "small", "overrides": {}, "batch": (6, 32), "ae_batch": (4, 32)},
}
"""The sizes the check runs at: a preset, overrides, and the (sequences, length) of the two batches."""


ALGOS = ("mwm", "dreamerv2")
"""The methods the check covers: MWM against ``younggyoseo/MWM``, DreamerV2 against ``danijar/dreamerv2``."""


def check_config(size: str, algo: str = "mwm") -> MWMConfig:
    """The config of a check size (fp32, every other field as the preset's and, for DreamerV2, its own)."""
    spec = SIZES[size]
    batch, length = spec["batch"]
    ae_batch, ae_length = spec["ae_batch"]
    overrides = dict(spec["overrides"]) if algo == "mwm" else DreamerV2.preset_defaults(spec["preset"])
    overrides |= {"amp": "none", "batch_size": batch, "batch_length": length, "ae_batch_size": ae_batch * ae_length}
    return get_config(spec["preset"], **overrides)


def _require(config: MWMConfig, fields: dict) -> None:
    for name, theirs in fields.items():
        if getattr(config, name) != theirs:
            raise ValueError(f"the authors' code has {name}={theirs!r}; this config has {getattr(config, name)!r}")


def _optimizers(config: MWMConfig, names: tuple[str, ...]) -> dict:
    return {
        f"{opt}.{key}": value for opt in names for key, value in (("eps", config.adam_eps), ("clip", config.grad_clip))
    }


def authors_config_dreamerv2(config: MWMConfig) -> dict:
    """danijar/dreamerv2's ``configs.yaml`` overrides (on ``defaults``) that build the DreamerV2 baseline's agent."""
    _require(
        config,
        {
            "dreamer_encoder": "cnn",
            "img_in_activation": True,
            "free_bits_per_element": False,
            "reward_dist": "gaussian",
            "reward_norm_momentum": None,
            "actor_std_form": "dreamerv2",
            "critic_dist": "gaussian",
            "head_out_scale": 1.0,
            "decay_kernels_only": False,
            "adam_eps_hat": True,
            "discount_head": False,
            "reconstruction_scale": 1.0,
            "reward_scale": 1.0,
        },
    )
    common = {"act": "elu", "norm": "none", "cnn_depth": config.cnn_depth, "mlp_keys": "$^", "cnn_keys": "image"}
    head = {"layers": config.mlp_layers, "units": config.units, "act": "elu", "norm": "none"}
    return {
        "precision": 32,
        "render_size": [config.image_size, config.image_size],
        "dataset.batch": config.batch_size,
        "dataset.length": config.batch_length,
        "encoder": {**common, "cnn_kernels": [4, 4, 4, 4], "mlp_layers": [400]},
        "decoder": {**common, "cnn_kernels": [5, 5, 6, 6], "mlp_layers": [400]},
        "rssm": {
            **{"ensemble": 1, "hidden": config.hidden, "deter": config.deter, "stoch": config.stoch},
            **{"discrete": config.classes, "act": "elu", "norm": "none", "std_act": "sigmoid2", "min_std": 0.1},
        },
        "reward_head": {**head, "dist": "mse"},
        "actor": {**head, "dist": "trunc_normal", "min_std": config.actor_min_std},
        "critic": {**head, "dist": "mse"},
        "kl": {"free": config.free_bits, "forward": False, "balance": config.kl_balance, "free_avg": True},
        "loss_scales.kl": config.kl_scale,
        "grad_heads": ["decoder", "reward"],
        "pred_discount": False,
        "clip_rewards": "identity",
        "model_opt": {"opt": "adam", "lr": config.model_lr, "wd": config.model_weight_decay},
        "actor_opt": {"opt": "adam", "lr": config.actor_lr, "wd": config.ac_weight_decay},
        "critic_opt": {"opt": "adam", "lr": config.critic_lr, "wd": config.ac_weight_decay},
        **_optimizers(config, ("model_opt", "actor_opt", "critic_opt")),
        "discount": config.gamma,
        "discount_lambda": config.lambda_,
        "imag_horizon": config.horizon,
        "actor_ent": config.actor_entropy,
        "actor_grad": "dynamics",
        "slow_target": True,
        "slow_target_update": config.target_update_every,
        "slow_target_fraction": 1,
        "reward_norm": {"momentum": 1.0, "scale": 1.0, "eps": 1e-8},
    }


def authors_config(config: MWMConfig, ae_batch: tuple[int, int]) -> dict:
    """The authors' ``configs.yaml`` overrides (on ``defaults`` + ``metaworld``) that build ``config``'s agent.

    Raises ``ValueError`` where the authors' code cannot express ``config`` (their stem is fixed at the AE
    width / 8, / 4, / 2; their world model reads all 65 tokens; conv masking only).
    """
    width = config.ae_width
    if tuple(config.stem_channels) != (width // 8, width // 4, width // 2):
        raise ValueError(
            f"the authors' conv stem has width/8, /4, /2 = {(width // 8, width // 4, width // 2)} channels; "
            f"this config's stem is {tuple(config.stem_channels)}"
        )
    _require(
        config,
        {
            "mask_type": "conv",
            "wm_input": "all",
            "reward_dist": "symlog",
            "actor_std_form": "mwm",
            "critic_dist": "mse",
            "head_out_scale": 0.1,
            "decay_kernels_only": True,
            "free_bits_per_element": True,
            "img_in_activation": False,
            "ae_reward_input": "last_patch",
            "adam_eps_hat": True,
            "discount_head": False,
            "ae_reward_head": True,
            "reconstruction_scale": 1.0,
            "reward_scale": 1.0,
            "ae_reward_scale": 1.0,
        },
    )
    layers = [config.units] * config.mlp_layers
    return {
        "precision": 32,
        "render_size": [config.image_size, config.image_size],
        "dataset.batch": config.batch_size,
        "dataset.length": config.batch_length,
        "mae_dataset.batch": ae_batch[0],
        "mae_dataset.length": ae_batch[1],
        "mask_ratio": config.mask_ratio,
        "mae.img_size": config.image_size,
        "mae.patch_size": config.patch_size,
        "mae.embed_dim": width,
        "mae.depth": config.ae_depth,
        "mae.num_heads": config.ae_heads,
        "mae.decoder_embed_dim": config.ae_decoder_width,
        "mae.decoder_depth": config.ae_decoder_depth,
        "mae.decoder_num_heads": config.ae_decoder_heads,
        "wm_flat_vit.img_size": config.grid,
        "wm_flat_vit.embed_dim": config.wm_width,
        "wm_flat_vit.depth": config.wm_depth,
        "wm_flat_vit.num_heads": config.wm_heads,
        "wm_flat_vit.decoder_embed_dim": config.wm_width,
        "wm_flat_vit.decoder_depth": config.wm_decoder_depth,
        "wm_flat_vit.decoder_num_heads": config.wm_decoder_heads,
        "wm_flat_vit.in_chans": width,
        "rssm.hidden": config.hidden,
        "rssm.deter": config.deter,
        "rssm.stoch": config.stoch,
        "rssm.discrete": config.classes,
        "reward_head.layers": layers,
        "actor.layers": layers,
        "critic.layers": layers,
        "actor.min_std": config.actor_min_std,
        "imag_horizon": config.horizon,
        "discount": config.gamma,
        "discount_lambda": config.lambda_,
        "aent.scale": config.actor_entropy,
        "wmkl.scale": config.kl_scale,
        "wmkl_minloss": config.free_bits,
        "wmkl_balance": config.kl_balance,
        "reward_norm.momentum": 1.0 if config.reward_norm_momentum is None else config.reward_norm_momentum,
        "slow_target_update": config.target_update_every,
        "model_opt.lr": config.model_lr,
        "model_opt.wd": config.model_weight_decay,
        "mae_opt.lr": config.ae_lr,
        "mae_opt.wd": config.ae_weight_decay,
        "mae_opt.warmup": config.ae_warmup,
        "actor_opt.lr": config.actor_lr,
        "critic_opt.lr": config.critic_lr,
        "actor_opt.wd": config.ac_weight_decay,
        "critic_opt.wd": config.ac_weight_decay,
        **_optimizers(config, ("model_opt", "mae_opt", "actor_opt", "critic_opt")),
    }


def build_policy(config: MWMConfig, algo: str = "mwm") -> DreamerPolicy:
    """An MWM or DreamerV2 policy for 64x64 frames and Meta-World's 4-d actions, on the CPU."""
    observation = spaces.Box(0, 255, (3, config.image_size, config.image_size), np.uint8)
    action = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
    return (MWMPolicy if algo == "mwm" else DreamerV2Policy)(observation, action, config=config)


# --- weights: the authors' module paths -> our parameters -------------------------------------------------


def _vit_rules(ours: str, theirs: str, block: str, norm: str) -> list[tuple[str, str]]:
    parts = {"norm1.weight": "norm1/gamma", "norm1.bias": "norm1/beta", "norm2.weight": "norm2/gamma"}
    parts |= {"norm2.bias": "norm2/beta", "attn.qkv.": "attn/qkv/", "attn.proj.": "attn/proj/"}
    parts |= {"mlp.0.": "mlp/fc1/", "mlp.2.": "mlp/fc2/"}
    rules = [(rf"{ours}\.blocks\.(\d+)\.{re.escape(a)}", rf"{theirs}/{block}_\1/{b}") for a, b in parts.items()]
    return rules + [
        (rf"{ours}\.norm\.weight", f"{theirs}/{norm}/gamma"),
        (rf"{ours}\.norm\.bias", f"{theirs}/{norm}/beta"),
    ]


_SHARED_RULES: list[tuple[str, str]] = [
    (r"world_model\.reward_head\.hidden\.(\d+)\.", "heads_reward/dense{half}/"),
    (r"world_model\.reward_head\.out\.", "heads_reward/out/out/"),
    (r"actor_critic\.actor\.net\.hidden\.(\d+)\.", "actor/dense{half}/"),
    (r"actor_critic\.actor\.net\.out\.", "actor/out/{out,std}/"),
    (r"actor_critic\.critic\.net\.hidden\.(\d+)\.", "critic/dense{half}/"),
    (r"actor_critic\.critic\.net\.out\.", "critic/out/out/"),
    (r"actor_critic\.target_critic\.net\.hidden\.(\d+)\.", "target_critic/dense{half}/"),
    (r"actor_critic\.target_critic\.net\.out\.", "target_critic/out/out/"),
]
_RULES: list[tuple[str, str]] = [
    (r"autoencoder\.cls_token", "mae_encoder/cls_token/cls_token"),
    (r"autoencoder\.stem\.0\.", "mae_encoder/early_conv_0/"),
    (r"autoencoder\.stem\.2\.", "mae_encoder/early_conv_1/"),
    (r"autoencoder\.stem\.4\.", "mae_encoder/early_conv_2/"),
    (r"autoencoder\.stem\.6\.", "mae_encoder/early_conv_proj/"),
    *_vit_rules(r"autoencoder\.encoder", "mae_encoder", "vit_encoder_block", "vit_encoder_norm"),
    (r"autoencoder\.decoder_embed\.", "mae_decoder/decoder_embed/"),
    (r"autoencoder\.mask_token", "mae_decoder/mask_token/mask_token"),
    *_vit_rules(r"autoencoder\.decoder", "mae_decoder", "vit_decoder_block", "vit_decoder_norm"),
    (r"autoencoder\.pixel_head\.", "mae_decoder/vit_decoder_pred/"),
    (r"autoencoder\.reward_head\.", "mae_decoder/vit_reward_pred/"),
    (r"world_model\.encoder\.embed\.", "wm_vit_encoder/encoder_embed/"),
    *_vit_rules(r"world_model\.encoder\.vit", "wm_vit_encoder", "vit_encoder_block", "vit_encoder_norm"),
    (r"world_model\.decoder\.mask_token", "wm_vit_decoder/mask_token/mask_token"),
    (r"world_model\.decoder\.feature_in\.", "wm_vit_decoder/decoder_embed/"),
    *_vit_rules(r"world_model\.decoder\.vit", "wm_vit_decoder", "vit_decoder_block", "vit_decoder_norm"),
    (r"world_model\.decoder\.out\.", "wm_vit_decoder/vit_decoder_pred/"),
    (r"world_model\.rssm\.img_in\.", "rssm/img_in/"),
    (r"world_model\.rssm\.gru\.layer\.", "rssm/_cell/_layer/"),
    (r"world_model\.rssm\.gru\.norm\.weight", "rssm/_cell/_norm/scale"),
    (r"world_model\.rssm\.gru\.norm\.bias", "rssm/_cell/_norm/offset"),
    (r"world_model\.rssm\.img_out\.0\.", "rssm/img_out/"),
    (r"world_model\.rssm\.prior_logits\.", "rssm/img_dist/"),
    (r"world_model\.rssm\.obs_out\.0\.", "rssm/obs_out/"),
    (r"world_model\.rssm\.post_logits\.", "rssm/obs_dist/"),
]


_RULES += _SHARED_RULES
_DREAMERV2_RULES: list[tuple[str, str]] = [
    (r"world_model\.encoder\.net\.(\d+)\.", "encoder/conv{half}/"),
    (r"world_model\.decoder\.dense\.", "heads_decoder/convin/"),
    (r"world_model\.decoder\.net\.(\d+)\.", "heads_decoder/conv{half}/"),
    (r"world_model\.rssm\.img_in\.", "rssm/img_in/"),
    (r"world_model\.rssm\.gru\.layer\.", "rssm/_cell/_layer/"),
    (r"world_model\.rssm\.gru\.norm\.weight", "rssm/_cell/_norm/gamma"),
    (r"world_model\.rssm\.gru\.norm\.bias", "rssm/_cell/_norm/beta"),
    (r"world_model\.rssm\.img_out\.0\.", "rssm/img_out_0/"),
    (r"world_model\.rssm\.prior_logits\.", "rssm/img_dist_0/"),
    (r"world_model\.rssm\.obs_out\.0\.", "rssm/obs_out/"),
    (r"world_model\.rssm\.post_logits\.", "rssm/obs_dist/"),
    *_SHARED_RULES,
]
"""Our DreamerV2 parameters and danijar/dreamerv2's variables (its one-member ``EnsembleRSSM``)."""


def authors_names(ours: str, algo: str = "mwm") -> list[str]:
    """The authors' variable path(s) of our parameter ``ours`` (two for the actor's output: mean and std)."""
    for pattern, replacement in _RULES if algo == "mwm" else _DREAMERV2_RULES:
        match = re.match(pattern, ours)
        if match is None:
            continue
        rest = ours[match.end() :]
        target = replacement
        if "{half}" in target:  # our Sequential of Linear, ELU: index 2i is the authors' dense{i}
            target = target.replace("{half}", str(int(match.group(1)) // 2))
        else:
            target = match.expand(target) if match.groups() else target
        suffix = {"weight": "kernel", "bias": "bias", "": ""}[rest]
        if target.startswith("rssm/_cell/_norm/") or not rest:  # a norm's gain and offset, a token: named in full
            suffix = ""
        if "{out,std}" in target:
            return [target.replace("{out,std}", part) + suffix for part in ("out", "std")]
        return [target + suffix]
    raise KeyError(f"no authors' variable for {ours!r}")


def to_ours(
    name: str, arrays: list[np.ndarray], like: torch.Tensor, embed_grid: tuple[int, int] | None = None
) -> torch.Tensor:
    """The authors' array(s) of our parameter ``name`` in our layout: dense kernels transposed, conv kernels
    HWIO (transposed convs HWOI) -> OIHW (IOHW), the actor's mean and std layers stacked, the MWM RSSM's padded
    action rows dropped; with ``embed_grid`` (DreamerV2's (channels, side) CNN embedding), the posterior's
    embedding inputs reordered from TensorFlow's (h, w, c) flattening to ours (c, h, w)."""
    parts = []
    for array in arrays:
        array = np.asarray(array, np.float32)
        if array.ndim == 4:
            array = array.transpose(3, 2, 0, 1)
        elif array.ndim == 2:
            array = array.T
        parts.append(array)
    array = np.concatenate(parts, 0) if len(parts) > 1 else parts[0]
    if name.endswith("rssm.img_in.weight"):
        array = array[:, : like.shape[1]]  # MWM's input: stoch, then the action padded to 50 entries
    if embed_grid is not None and name.endswith("rssm.obs_out.0.weight"):
        channels, side = embed_grid
        deter = array.shape[1] - channels * side * side
        embed = array[:, deter:].reshape(-1, side, side, channels).transpose(0, 3, 1, 2).reshape(array.shape[0], -1)
        array = np.concatenate([array[:, :deter], embed], 1)
    if tuple(array.shape) != tuple(like.shape):
        raise ValueError(f"{name}: the authors' {tuple(array.shape)} does not fit our {tuple(like.shape)}")
    return torch.from_numpy(np.ascontiguousarray(array))


def algo_of(policy: DreamerPolicy) -> str:
    """``"mwm"`` or ``"dreamerv2"``."""
    return "mwm" if isinstance(policy, MWMPolicy) else "dreamerv2"


def embed_grid(policy: DreamerPolicy) -> tuple[int, int] | None:
    """DreamerV2's CNN embedding as (channels, side); ``None`` for MWM."""
    if algo_of(policy) == "mwm":
        return None
    channels = 8 * policy.config.cnn_depth
    return channels, int(round((policy.world_model.encoder.out_dim / channels) ** 0.5))


def authors_tensors(policy: DreamerPolicy, arrays: dict[str, np.ndarray], prefix: str) -> dict[str, torch.Tensor]:
    """Every parameter of ``policy`` from the authors' arrays under ``prefix`` (e.g. ``"weights/init/"``)."""
    algo, grid = algo_of(policy), embed_grid(policy)
    return {
        name: to_ours(name, [arrays[prefix + tf] for tf in authors_names(name, algo)], p, grid)
        for name, p in policy.named_parameters()
    }


def load_authors_weights(policy: DreamerPolicy, arrays: dict[str, np.ndarray], prefix: str = "weights/init/") -> None:
    """Set every parameter of ``policy`` (the target critic's too) to the authors' weights."""
    weights = authors_tensors(policy, arrays, prefix)
    with torch.no_grad():
        for name, p in policy.named_parameters():
            p.copy_(weights[name])


# --- the random draws --------------------------------------------------------------------------------------


def draw_queues(arrays: dict[str, np.ndarray]) -> dict[str, list[np.ndarray]]:
    """The authors' draws per site, in order: ``mask``, ``onehot``, ``trunc_normal`` (``mask0``, the sorted and
    unused draw of an unmasked pass, is left out: our unmasked pass draws nothing)."""
    queues: dict[str, list[np.ndarray]] = {}
    for key in sorted(k for k in arrays if k.startswith("draws/")):
        _, site, _ = key.split("/")
        if site != "mask0":
            queues.setdefault(site, []).append(np.asarray(arrays[key]))
    return queues


@contextlib.contextmanager
def replayed_draws(policy: DreamerPolicy, queues: dict[str, list[np.ndarray]]) -> Iterator[None]:
    """Within the block, our three samplers take the authors' draws, in order, from ``queues``."""
    original_rand, original_rand_like = torch.rand, torch.rand_like
    original_one_hot = rssm_module.sample_one_hot_straight_through
    original_rsample = TruncatedNormal.rsample
    autoencoder = getattr(policy, "autoencoder", None)

    def pop(site: str) -> torch.Tensor:
        if not queues.get(site):
            raise RuntimeError(f"our updates drew more {site!r} samples than the authors' did")
        return torch.from_numpy(queues[site].pop(0))

    @contextlib.contextmanager
    def rand_returns(value: torch.Tensor):
        torch.rand = lambda *args, **kwargs: value
        torch.rand_like = lambda *args, **kwargs: value
        try:
            yield
        finally:
            torch.rand, torch.rand_like = original_rand, original_rand_like

    def random_mask(batch, device, mask_ratio):
        noise = pop("mask")
        if tuple(noise.shape) != (batch, autoencoder.num_patches):
            raise RuntimeError(f"masking noise {tuple(noise.shape)} for {batch} frames")
        with rand_returns(noise):
            return type(autoencoder).random_mask(autoencoder, batch, device, mask_ratio)

    def one_hot(logits: torch.Tensor) -> torch.Tensor:
        index = pop("onehot")[0].long().unsqueeze(-1)  # (B, S, 1): the class the authors' Gumbel-max drew
        if index.shape != (*logits.shape[:-1], 1):
            raise RuntimeError(f"categorical draws {tuple(index.shape[:-1])} for logits {tuple(logits.shape)}")
        cdf = torch.softmax(logits.detach(), -1).float().cumsum(-1)
        upper = cdf.gather(-1, index)
        lower = torch.where(index > 0, cdf.gather(-1, (index - 1).clamp(min=0)), torch.zeros_like(upper))
        with rand_returns((lower + upper) / 2):  # a uniform inside that class's interval of our inverse CDF
            return original_one_hot(logits)

    def rsample(self) -> torch.Tensor:
        with rand_returns(pop("trunc_normal")[0].to(self.loc.dtype)):
            return original_rsample(self)

    if autoencoder is not None:
        autoencoder.random_mask = random_mask
    rssm_module.sample_one_hot_straight_through = one_hot
    TruncatedNormal.rsample = rsample
    try:
        yield
    finally:
        if autoencoder is not None:
            del autoencoder.random_mask  # the class's method again
        rssm_module.sample_one_hot_straight_through = original_one_hot
        TruncatedNormal.rsample = original_rsample
        torch.rand, torch.rand_like = original_rand, original_rand_like


# --- running our updates -----------------------------------------------------------------------------------


def torch_batch(arrays: dict[str, np.ndarray], prefix: str) -> dict[str, torch.Tensor]:
    """The authors' (B, T, H, W, C) batch as our world-model batch: (B, T, C, H, W) frames, float flags."""
    image = torch.from_numpy(np.ascontiguousarray(np.asarray(arrays[prefix + "image"]).transpose(0, 1, 4, 2, 3)))
    flags = {
        k: torch.from_numpy(np.asarray(arrays[prefix + k]).astype(np.float32)) for k in ("is_first", "is_terminal")
    }
    return {
        "observation": image,
        "action": torch.from_numpy(np.asarray(arrays[prefix + "action"], np.float32)),
        "reward": torch.from_numpy(np.asarray(arrays[prefix + "reward"], np.float32)),
        **flags,
    }


@contextlib.contextmanager
def _captured(policy: DreamerPolicy, store: dict[str, torch.Tensor]) -> Iterator[None]:
    """Record, while in the block, what the authors' side records: gradients before clipping, the RSSM's
    filtering, the imagined rollout, the normalised rewards and the lambda-returns."""
    names = {id(p): n for n, p in policy.named_parameters()}
    original_clip = torch.nn.utils.clip_grad_norm_
    rssm, ac = policy.world_model.rssm, policy.actor_critic
    original_observe, original_imagine = rssm.observe, ac.imagine
    original_lambda = behavior_module.lambda_return

    def clip(parameters, *args, **kwargs):
        parameters = list(parameters)
        for p in parameters:
            if p.grad is not None:
                store[f"grads/{names[id(p)]}"] = p.grad.detach().clone()
        return original_clip(parameters, *args, **kwargs)

    def observe(embed, action, is_first, state=None):
        post, prior = original_observe(embed, action, is_first, state)
        store.update({"wm/embed": embed.detach(), "wm/post_logits": post["logits"].detach()})
        store.update({"wm/prior_logits": prior["logits"].detach(), "wm/deter": post["deter"].detach()})
        store["wm/post_stoch"] = post["stoch"].detach().unflatten(-1, (rssm.stoch, rssm.classes))
        return post, prior

    def imagine(world_model, start, horizon):
        seq = original_imagine(world_model, start, horizon)
        store.update({"ac/feat": seq["feature"].detach(), "ac/action": seq["action"].detach()})
        store["ac/entropy"] = seq["entropy"].detach()
        return seq

    def lambda_return(reward, value, discount, bootstrap, lambda_):
        target = original_lambda(reward, value, discount, bootstrap, lambda_)
        store.update({"ac/target": target.detach(), "ac/target_value": torch.cat([value, bootstrap[None]]).detach()})
        return target

    hook = ac.reward_normalizer.register_forward_hook(lambda m, i, o: store.__setitem__("ac/reward", o.detach()))
    torch.nn.utils.clip_grad_norm_ = clip
    rssm.observe, ac.imagine = observe, imagine
    behavior_module.lambda_return = lambda_return
    try:
        yield
    finally:
        hook.remove()
        torch.nn.utils.clip_grad_norm_ = original_clip
        del rssm.observe, ac.imagine  # the classes' methods again
        behavior_module.lambda_return = original_lambda


def run_updates(
    policy: DreamerPolicy, arrays: dict[str, np.ndarray], iterations: int, record: set[int]
) -> dict[int, dict[str, torch.Tensor]]:
    """Our ``iterations`` updates on the authors' batches and draws: per iteration (MWM) an AE update on the AE
    batch, then a world-model and an actor-critic update on the world-model batch (the authors' ``train_mae``,
    then ``train``). Returns, per recorded iteration, what the authors' side records, under the same keys."""
    queues = draw_queues(arrays)
    batch = torch_batch(arrays, "batch/")
    mwm = algo_of(policy) == "mwm"
    if mwm:
        ae = torch_batch(arrays, "mae_batch/")
        frames, ae_reward = ae["observation"].flatten(0, 1), ae["reward"].flatten()
    results: dict[int, dict[str, torch.Tensor]] = {}
    with replayed_draws(policy, queues):
        for iteration in range(iterations):
            store: dict[str, torch.Tensor] = {}
            with _captured(policy, store):
                metrics = {}
                if mwm:
                    metrics |= {f"ae/{k}": v for k, v in policy.autoencoder_update(frames, ae_reward).items()}
                post, wm = policy.world_model_update(batch)
                metrics |= {f"wm/{k}": v for k, v in wm.items()}
                metrics |= {f"ac/{k}": v for k, v in policy.behavior_update(post).items()}
            if iteration in record:
                store |= {f"metric/{k}": v.detach().double() for k, v in metrics.items()}
                store |= {f"weights/{n}": p.detach().clone() for n, p in policy.named_parameters()}
                results[iteration] = store
    left = {site: len(q) for site, q in queues.items() if q}
    if left:
        raise RuntimeError(f"the authors drew more samples than our updates used: {left}")
    return results


# --- comparing ---------------------------------------------------------------------------------------------

METRICS = {
    # ours -> the authors' metric (their ``train_mae``, ``WorldModel.train``, ``ActorCritic.train``)
    "ae/ae_loss": "ae/mae_loss",
    "ae/ae_pixel_loss": "ae/image_loss",
    "ae/ae_reward_loss": "ae/mae_reward_loss",
    "ae/ae_grad_norm": "ae/mae_grad_norm",
    "wm/model_loss": "wm/model_loss",
    "wm/kl_loss": "wm/kl_loss",
    "wm/kl": "wm/model_kl",
    "wm/reconstruction_loss": "wm/feature_loss",
    "wm/reward_loss": "wm/reward_loss",
    "wm/prior_entropy": "wm/prior_ent",
    "wm/post_entropy": "wm/post_ent",
    "wm/model_grad_norm": "wm/model_grad_norm",
    "ac/actor_loss": "ac/actor_loss",
    "ac/critic_loss": "ac/critic_loss",
    "ac/critic_value": "ac/critic",
    "ac/actor_grad_norm": "ac/actor_grad_norm",
    "ac/critic_grad_norm": "ac/critic_grad_norm",
    "ac/reward_magnitude": "ac/reward_magnitude",
}
"""Our update metrics and the MWM authors' of the same term."""
DREAMERV2_METRICS = {
    **{k: v for k, v in METRICS.items() if not k.startswith("ae/") and k != "wm/reconstruction_loss"},
    "wm/reconstruction_loss": "wm/image_loss",
}
"""Our DreamerV2 update metrics and danijar/dreamerv2's of the same term."""


INTERMEDIATES = (
    *("wm/embed", "wm/post_logits", "wm/prior_logits", "wm/post_stoch", "wm/deter"),
    *("ac/feat", "ac/action", "ac/reward", "ac/target"),
)
"""The intermediate tensors both sides record: the RSSM's embeddings, logits, samples and states over the
window; the imagined features and actions, the normalised imagined rewards, the lambda-returns."""


def _row(term: str, ours: torch.Tensor, theirs: np.ndarray) -> dict:
    ours_np = ours.detach().double().cpu().numpy()
    theirs = np.asarray(theirs, np.float64)
    if ours_np.shape != theirs.shape:
        raise ValueError(f"{term}: our shape {ours_np.shape}, the authors' {theirs.shape}")
    error = float(np.linalg.norm((ours_np - theirs).ravel()))
    scale = float(np.linalg.norm(theirs.ravel()))
    row = {"term": term, "ours": float(np.linalg.norm(ours_np.ravel())), "authors": scale}
    if ours_np.size == 1:
        row["ours"], row["authors"] = float(ours_np.ravel()[0]), float(theirs.ravel()[0])
    row["abs_error"] = error
    row["rel_error"] = error / scale if scale > 0 else (0.0 if error == 0 else math.inf)
    return row


def _authors_metrics(arrays: dict[str, np.ndarray], prefix: str, algo: str) -> dict[str, float]:
    """The authors' metrics of one iteration under our names. DreamerV2's Gaussian heads (decoder, reward,
    critic) report negative log-likelihoods; ours leave out their constant, ½ log 2π a dimension, which is
    taken off theirs here."""
    names = METRICS if algo == "mwm" else DREAMERV2_METRICS
    values = {ours: float(arrays[prefix + "metric/" + theirs]) for ours, theirs in names.items()}
    if algo == "dreamerv2":
        constant = 0.5 * math.log(2 * math.pi)
        pixels = int(np.prod(arrays["batch/image"].shape[2:]))
        values["wm/reconstruction_loss"] -= constant * pixels
        values["wm/reward_loss"] -= constant
        values["wm/model_loss"] -= constant * (pixels + 1)
        if prefix + "ac/weight" in arrays:  # the critic's loss is weighted by the cumulative discount
            values["ac/critic_loss"] -= constant * float(np.asarray(arrays[prefix + "ac/weight"])[:-1].mean())
        else:
            del values["ac/critic_loss"]
    return values


def compare(
    policy: DreamerPolicy, ours: dict[int, dict[str, torch.Tensor]], arrays: dict[str, np.ndarray]
) -> list[dict]:
    """A row per term and recorded iteration: both sides' values (scalars) or norms (tensors), the absolute and
    relative (to the authors') L2 error. Terms: every metric of :data:`METRICS` (MWM) or
    :data:`DREAMERV2_METRICS`, the intermediate tensors, every parameter's gradient (where the authors' side kept
    them) and every weight after the iteration."""
    rows = []
    algo, grid = algo_of(policy), embed_grid(policy)
    likes = dict(policy.named_parameters())  # the target critic's too
    for iteration, store in sorted(ours.items()):
        prefix = f"it{iteration}/"

        def found(key: str, prefix: str = prefix) -> bool:
            return prefix + key in arrays

        for mine, theirs in _authors_metrics(arrays, prefix, algo).items():
            if f"metric/{mine}" in store:
                rows.append({"iteration": iteration, **_row(mine, store[f"metric/{mine}"], np.float64(theirs))})
        # The authors' actor entropy and target-critic mean are over states 0..H-2 and 0..H.
        derived = {
            "ac/actor_entropy": (store["ac/entropy"][:-1].mean(), "metric/ac/actor_ent"),
            "ac/target_critic_value": (store["ac/target_value"].mean(), "metric/ac/critic_slow"),
            "ac/lambda_return": (store["ac/target"].mean(), "metric/ac/critic_target"),
        }
        derived |= {key: (store[key], key) for key in INTERMEDIATES}
        for term, (value, key) in derived.items():
            if found(key):  # a record may keep the intermediate tensors of some iterations only
                theirs = np.asarray(arrays[prefix + key])
                if term == "wm/embed" and grid is not None:  # TensorFlow flattens the CNN's output (h, w, c)
                    channels, side = grid
                    theirs = theirs.reshape(*theirs.shape[:-1], side, side, channels)
                    theirs = np.moveaxis(theirs, -1, -3).reshape(*theirs.shape[:-3], -1)
                rows.append({"iteration": iteration, **_row(term, value, theirs)})
        for name, like in likes.items():
            tf_names = authors_names(name, algo)
            for kind, key in (("grad", "grads"), ("weight", "weights")):
                if all(found(f"{key}/{n}") for n in tf_names) and f"{key}/{name}" in store:
                    theirs = to_ours(name, [arrays[prefix + f"{key}/{n}"] for n in tf_names], like, grid)
                    row = _row(f"{kind}/{name}", store[f"{key}/{name}"], theirs.numpy())
                    rows.append({"iteration": iteration, **row})
    return rows


TOLERANCE = 1e-4
"""A relative error above this needs a cause (float32 rounding stays near 1e-6)."""
CAUSES = [
    (
        r"(grad|weight)/.*\.attn\.qkv\.bias",
        "the key part of the qkv bias: softmax is invariant to it, so its gradient is rounding noise (~1e-9) in "
        "both frameworks, which Adam turns into steps of either sign",
    ),
]
"""Known causes of errors above :data:`TOLERANCE`, by term pattern."""


def cause_of(term: str) -> str | None:
    """The known cause of a large error in ``term``, if any."""
    return next((cause for pattern, cause in CAUSES if re.search(pattern, term)), None)


def check(arrays: dict[str, np.ndarray], config: MWMConfig | None = None) -> list[dict]:
    """Our side on the authors' record (``config``: the record's size and method's :func:`check_config`):
    :func:`compare`'s rows, each above :data:`TOLERANCE` with its ``cause`` (``"unexplained"`` where none is
    known)."""
    spec = json.loads(str(arrays["meta/spec"]))
    algo = spec.get("code", "mwm")
    torch.manual_seed(spec["weights_seed"])  # our own initialisation, overwritten by theirs
    policy = build_policy(config or check_config(spec["size"], algo), algo)
    load_authors_weights(policy, arrays)
    ours = run_updates(policy, arrays, spec["iterations"], set(spec["record"]))
    rows = compare(policy, ours, arrays)
    for row in rows:
        if row["rel_error"] > TOLERANCE:
            row["cause"] = cause_of(row["term"]) or "unexplained"
    return rows
