"""Every hyperparameter in one place, with the paper's values (its appendix, the authors' code) as defaults."""

from __future__ import annotations

import ast
import dataclasses
import numbers
from dataclasses import dataclass, field

POSITIVE_INTS = (
    *("image_size", "patch_size", "ae_width", "ae_depth", "ae_heads", "ae_decoder_width", "ae_decoder_depth"),
    *("ae_decoder_heads", "ae_batch_size", "wm_width", "wm_depth", "wm_heads", "wm_decoder_depth", "wm_decoder_heads"),
    *("deter", "hidden", "stoch", "classes", "units", "mlp_layers", "batch_size", "batch_length", "horizon"),
    *("target_update_every", "train_every", "buffer_size", "cnn_depth"),
)
"""Sizes and periods of :class:`MWMConfig` that must be at least 1."""
NONNEGATIVE = (
    *("ae_warmup", "ae_init_updates", "pretrain_updates", "learning_starts", "free_bits", "actor_entropy"),
    *("ae_lr", "model_lr", "actor_lr", "critic_lr", "ae_weight_decay", "model_weight_decay", "ac_weight_decay"),
    *("adam_eps", "grad_clip", "kl_scale", "reconstruction_scale", "reward_scale", "discount_scale"),
    "ae_reward_scale",
)
"""Counts, rates and weights of :class:`MWMConfig` that must be at least 0."""


@dataclass
class MWMConfig:
    """Hyperparameters of MWM (and of the DreamerV2 baseline, which shares the RSSM and behaviour).

    Defaults are the paper's Meta-World settings; :func:`get_config` applies a suite preset.
    Units: ``learning_starts``, ``train_every`` and ``buffer_size`` count policy steps.
    """

    # --- Autoencoder (paper §4.1, appendix E.1) ---
    image_size: int = 64
    """Frame height and width."""
    patch_size: int = 8
    """Token grid cell: 64x64 frames give an 8x8 grid of 64 tokens."""
    stem_channels: tuple[int, ...] = (32, 64, 128)
    """Channels of the three 4x4 stride-2 convs of the stem (then a 1x1 conv to ``ae_width``)."""
    ae_width: int = 256
    ae_depth: int = 4
    ae_heads: int = 4
    ae_decoder_width: int = 256
    ae_decoder_depth: int = 3
    ae_decoder_heads: int = 4
    mlp_ratio: float = 4.0
    mask_ratio: float = 0.75
    """Fraction of conv tokens dropped per frame in the AE update (0 gives a plain autoencoder)."""
    mask_type: str = "conv"
    """``"conv"``: mask conv-stem feature tokens (MWM); ``"pixel"``: a patchify stem of 8x8 pixel patches (MAE)."""
    freeze_autoencoder: bool = False
    """Never update the autoencoder (e.g. one transferred from another task, appendix L)."""
    ae_reward_head: bool = True
    """Predict the frame's reward in the AE (appendix L); a reward token joins the decoder's input either way."""
    ae_reward_input: str = "last_patch"
    """What the AE's reward head (a dense layer to one output) reads: ``"last_patch"`` the last image patch's
    pixel prediction (the authors' code, which made the paper's curves: its decoder reassigns the variable
    that held the reward token's output) or ``"reward_token"`` the reward token's own output (the paper's
    text, and the authors' follow-up code)."""
    ae_reward_scale: float = 1.0
    ae_lr: float = 3e-4
    ae_weight_decay: float = 1e-6
    """Applied to every AE parameter (the authors' default pattern ``.*``)."""
    ae_warmup: int = 2500
    ae_batch_size: int = 1024
    """Frames per AE update (the official code: 32 sequences x 32 frames)."""
    ae_init_updates: int = 5000
    """AE-only updates right after random exploration."""
    ae_batch_from: str = "windows"
    """Where the AE's frames come from: ``"windows"`` the consecutive steps of world-model windows
    (``batch_length`` long, drawn with ``prioritize_ends``), ``ae_batch_size / batch_length`` of them (the
    authors' code: 32 chunks of 32 steps from the stream of 50-step sequences); ``"frames"`` single frames drawn
    uniformly (the paper's text: "a random minibatch")."""

    # --- World model (paper §4.2, appendix E.2) ---
    wm_input: str = "all"
    """World-model input: ``"all"`` 65 AE tokens (MWM) or ``"cls"`` the CLS token only (appendix I)."""
    wm_width: int = 128
    wm_depth: int = 2
    wm_heads: int = 4
    wm_decoder_depth: int = 2
    wm_decoder_heads: int = 4
    deter: int = 1024
    hidden: int = 1024
    stoch: int = 32
    classes: int = 32
    img_in_activation: bool = False
    """ELU after the prior's input layer: DreamerV2 has it, the authors' MWM code does not."""
    units: int = 512
    """Width of the reward, discount, actor and critic MLPs."""
    mlp_layers: int = 4
    head_out_scale: float = 0.1
    """Initial scale of the reward, discount and critic output layers and the actor's mean: Keras'
    ``VarianceScaling(scale, "fan_avg", "uniform")`` (the authors' MWM ``outscale: 0.1``; DreamerV2's heads
    keep Keras' Glorot default, 1.0). The actor's std layer is Glorot in both."""
    discount_head: bool = False
    """Predict episode continuation (RLBench, with early termination)."""
    kl_balance: float = 0.8
    kl_scale: float = 1.0
    reconstruction_scale: float = 1.0
    """Weight of the reconstruction term: MWM's token-feature loss (the authors' ``loss_scales.feature``), summed
    over the ``ae_width`` channels, so its weight against the KL and reward terms scales with the width;
    DreamerV2's pixel loss (their implicit ``image: 1.0``), summed over the same pixels at every size."""
    reward_scale: float = 1.0
    """Weight of the reward head's loss (the authors' ``loss_scales.reward``)."""
    discount_scale: float = 1.0
    """Weight of the discount head's loss (``loss_scales.discount``; DreamerV2 uses 5.0 on Atari)."""
    free_bits: float = 0.01
    free_bits_per_element: bool = True
    """MWM clips each (batch, time) KL at ``free_bits``; DreamerV2 clips the batch mean."""
    reward_dist: str = "symlog"
    """Reward head: ``"symlog"`` (MWM: MSE to symlog rewards, predictions through symexp) or ``"gaussian"``
    (DreamerV2: a unit-variance Gaussian on raw rewards, i.e. half the squared error)."""
    pretrain_updates: int = 0
    """World-model and actor-critic updates right after random exploration (DreamerV2 / APV ``pretrain``:
    100; MWM spends its start on ``ae_init_updates`` instead)."""
    model_lr: float = 3e-4
    model_weight_decay: float = 1e-6
    """Applied to weight matrices only (the authors' ``kernel`` pattern)."""
    batch_size: int = 50
    """World-model batch: sequences per update."""
    batch_length: int = 50
    """World-model batch: steps per sequence."""

    # --- Behaviour (DreamerV2's actor-critic) ---
    horizon: int = 15
    gamma: float = 0.99
    lambda_: float = 0.95
    actor_lr: float = 1e-4
    critic_lr: float = 1e-4
    ac_weight_decay: float = 1e-6
    actor_entropy: float = 1e-4
    actor_min_std: float = 0.1
    actor_max_std: float = 1.0
    actor_std_form: str = "mwm"
    """The actor's truncated normal: ``"mwm"`` std (max - min) sigmoid(x) + min from its raw output x (the
    authors' MWM code, TFP's ``TruncatedNormal``); ``"dreamerv2"`` std 2 sigmoid(x / 2) + min, in (min, min + 2),
    and samples clipped 1e-6 inside the bounds with a straight-through gradient (danijar/dreamerv2's
    ``trunc_normal``, its ``TruncNormalDist``; max unused)."""
    critic_dist: str = "mse"
    """The critic's loss: ``"mse"`` the squared error to the lambda-return (the authors' MWM ``MSEDist``);
    ``"gaussian"`` a unit-variance Gaussian's negative log-likelihood, half the squared error (DreamerV2; the
    paper's eq. 10)."""
    target_update_every: int = 100
    eval_state_mean: bool = True
    """``predict(deterministic=True)`` takes the actor's mode and, with ``True``, the RSSM posterior's mode, so
    that deterministic actions repeat exactly (SB3's contract). ``False`` is the authors' evaluation (their
    ``eval_state_mean: False``): the posterior sampled, as in training; the benchmark runner evaluates that
    way whatever this is (``predict(..., sample_posterior=True)``)."""
    reward_norm_momentum: float | None = 0.99
    """Imagined rewards divided by a running mean of their magnitude; ``None`` turns it off (DMC)."""

    # --- Optimisers (all four) ---
    adam_eps: float = 1e-5
    decay_kernels_only: bool = True
    """The world-model, actor and critic optimisers decay kernels only (dense matrices and conv filters: the
    authors' MWM ``wd_pattern: kernel``); ``False`` every weight (DreamerV2's default pattern ``.*``). The AE
    decays every weight."""
    adam_eps_hat: bool = True
    """Adam's epsilon as TensorFlow adds it (the authors' code): to ``sqrt(v)`` before the bias correction,
    i.e. PyTorch's ``eps / sqrt(1 - beta2^t)`` at step t; ``False``: PyTorch's epsilon."""
    grad_clip: float = 100.0

    # --- Schedule and replay ---
    learning_starts: int = 5000
    train_every: int = 5
    buffer_size: int = 2_000_000
    prioritize_ends: bool = True

    # --- DreamerV2 baseline only ---
    cnn_depth: int = 48
    """Channels of DreamerV2's first conv (then x2, x4, x8)."""
    dreamer_encoder: str = "cnn"
    """DreamerV2's image encoder and decoder: ``"cnn"`` or ``"vit"`` (appendix I, sized by the ``ae_*`` fields)."""

    # --- Precision ---
    amp: str = "none"
    """Autocast dtype for the updates: ``"none"`` (fp32), ``"bf16"``, ``"fp16"`` (CUDA only, with a
    gradient scaler per optimiser) or ``"auto"`` (bf16 where the device runs it natively, else fp32)."""
    compile: bool = False
    """``torch.compile`` the networks in place (falls back to eager where compilation fails)."""
    compile_mode: str = "default"
    """``torch.compile`` mode: ``"default"``, ``"reduce-overhead"`` (CUDA graphs on GPUs), ``"max-autotune"``."""

    # Extra, free-form notes kept with a saved model (e.g. the preset name).
    preset: str = field(default="metaworld")

    def __post_init__(self):
        self._check_types()
        choices = {
            "mask_type": ("conv", "pixel"),
            "wm_input": ("all", "cls"),
            "dreamer_encoder": ("cnn", "vit"),
            "reward_dist": ("symlog", "gaussian"),
            "actor_std_form": ("mwm", "dreamerv2"),
            "ae_reward_input": ("last_patch", "reward_token"),
            "critic_dist": ("mse", "gaussian"),
            "ae_batch_from": ("windows", "frames"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if not 0.0 <= self.mask_ratio < 1.0:
            raise ValueError(f"mask_ratio must be in [0, 1), got {self.mask_ratio}")
        for name in POSITIVE_INTS:
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        for name in NONNEGATIVE:
            if not getattr(self, name) >= 0:  # also NaN
                raise ValueError(f"{name} must be a number >= 0, got {getattr(self, name)!r}")
        for name in ("gamma", "lambda_", "kl_balance"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")
        if self.reward_norm_momentum is not None and not 0.0 <= self.reward_norm_momentum < 1.0:
            raise ValueError(f"reward_norm_momentum must be in [0, 1) or None, got {self.reward_norm_momentum!r}")
        if not self.head_out_scale > 0:
            raise ValueError(f"head_out_scale must be > 0, got {self.head_out_scale!r}")
        if not self.mlp_ratio > 0 or not self.actor_min_std > 0:
            raise ValueError(f"mlp_ratio and actor_min_std must be > 0, got {self.mlp_ratio!r}, {self.actor_min_std!r}")
        if self.actor_std_form == "mwm" and not self.actor_min_std <= self.actor_max_std:
            raise ValueError(f"actor_min_std {self.actor_min_std} exceeds actor_max_std {self.actor_max_std}")
        if len(self.stem_channels) != 3 or any(
            isinstance(c, bool) or not isinstance(c, numbers.Integral) or c < 1 for c in self.stem_channels
        ):
            raise ValueError(
                f"stem_channels must be three positive ints (one per stride-2 conv), got {self.stem_channels!r}"
            )

    def _check_types(self) -> None:
        """Each field holds its default's type (an int may stand for a float, a whole float such as 1e6 for an
        int), so that a ``--config batch_size=8.5`` or ``amp=True`` is an error here, not in a network."""
        for f in dataclasses.fields(self):
            value, default = getattr(self, f.name), f.default
            if isinstance(default, bool):
                ok = isinstance(value, bool)
            elif isinstance(default, int):
                if isinstance(value, float) and value.is_integer():  # 1e6 from a YAML file or --config
                    value = int(value)
                    setattr(self, f.name, value)
                ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
            elif isinstance(default, float):
                ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
                ok = ok or (value is None and f.name == "reward_norm_momentum")
            elif isinstance(default, str):
                ok = isinstance(value, str)
            elif isinstance(default, tuple):  # stem_channels: its entries are checked in __post_init__
                ok = isinstance(value, (tuple, list))
            else:  # a field without a plain default (none yet): its own checks, if any
                ok = True
            if not ok:
                kinds = {bool: "True or False", int: "an integer", float: "a number", str: "a string"}
                kind = kinds.get(type(default), "a tuple")
                raise ValueError(f"{f.name} must be {kind}, got {value!r} ({type(value).__name__})")

    def replace(self, **overrides) -> MWMConfig:
        """A copy with ``overrides`` applied; unknown names are an error."""
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise TypeError(f"Unknown MWM option(s) {unknown}; known options: {sorted(known)}")
        return dataclasses.replace(self, **overrides)

    @property
    def ae_window(self) -> int | None:
        """The window length the AE's frames are drawn in (``ae_batch_from="windows"``), else ``None``."""
        return self.batch_length if self.ae_batch_from == "windows" else None

    @property
    def grid(self) -> int:
        """Token grid side (8 for 64x64 frames)."""
        return self.image_size // self.patch_size

    @property
    def feature_size(self) -> int:
        """RSSM feature size F = S*K + deter."""
        return self.stoch * self.classes + self.deter


# Suite presets differ from the defaults exactly where the paper and SPEC say (Table 1).
PRESETS: dict[str, dict] = {
    "metaworld": {},
    "dmc": {"batch_size": 16, "reward_norm_momentum": None, "prioritize_ends": False},
    "rlbench": {"kl_scale": 0.1, "free_bits": 0.1, "discount_head": True},
    # Sized for a CPU: one 50K-env-step Meta-World run in ~2 hours on one core with native bf16
    # (docs/mwm.md, "Presets"). The paper's structure and schedule are unchanged; only widths, depths,
    # batches and the AE's initialisation are smaller.
    "small": {
        "stem_channels": (16, 32, 64),
        "ae_width": 128,
        "ae_depth": 2,
        "ae_decoder_width": 128,
        "ae_decoder_depth": 2,
        "ae_batch_size": 128,
        "ae_init_updates": 1000,
        "ae_warmup": 500,
        "wm_width": 64,
        "wm_depth": 1,
        "wm_decoder_depth": 1,
        "deter": 256,
        "hidden": 256,
        "stoch": 16,
        "classes": 16,
        "units": 256,
        "mlp_layers": 2,
        # 24 x 32 = 768 replayed steps per update (the paper: 2 500). 16 x 32 ran in ~88 minutes but learned
        # window-close more slowly (mean success over 20K-50K 0.33 against 0.58; benchmarks/results/learning_cpu).
        "batch_size": 24,
        "batch_length": 32,
        # 250K policy steps: the paper's smallest Meta-World budget (500K env steps), 3 GiB of frames.
        "buffer_size": 250_000,
        # Half the paper's 48, as MWM's stem and ViT widths halve: both agents shrunk alike.
        "cnn_depth": 24,
        "amp": "auto",
    },
    # Small widths and depths for tests and CPU demos; the paper's structure is unchanged.
    "tiny": {
        "stem_channels": (8, 16, 32),
        "ae_width": 32,
        "ae_depth": 1,
        "ae_heads": 2,
        "ae_decoder_width": 32,
        "ae_decoder_depth": 1,
        "ae_decoder_heads": 2,
        "ae_warmup": 20,
        "ae_batch_size": 64,
        # 64 frames as the authors draw them are 4 windows of 16 steps: on the tests' pixel task MWM's bf16
        # seed 0 then never learns (its greedy return stays at -66 against the random policy's -37 over
        # 3 000 steps); with frames drawn one by one it passes at 2 250 steps.
        "ae_batch_from": "frames",
        "ae_init_updates": 100,
        "wm_width": 32,
        "wm_depth": 1,
        "wm_heads": 2,
        "wm_decoder_depth": 1,
        "wm_decoder_heads": 2,
        "deter": 64,
        "hidden": 64,
        "stoch": 8,
        "classes": 8,
        "units": 64,
        "mlp_layers": 2,
        "batch_size": 8,
        "batch_length": 16,
        "horizon": 10,
        "model_lr": 1e-3,
        "actor_lr": 3e-4,
        "critic_lr": 3e-4,
        # The paper copies every 100 updates. On the tests' pixel task 50 learns on as many seeds as 20 or
        # more for both agents, where 100 fails DreamerV2's seed 1, which the learning test runs
        # (benchmarks/results/throughput.md, "The tiny preset's target-critic period").
        "target_update_every": 50,
        "learning_starts": 500,
        "train_every": 2,
        "buffer_size": 50_000,
        "cnn_depth": 8,
    },
}


def get_config(preset: str = "metaworld", **overrides) -> MWMConfig:
    """The config of a preset (``metaworld``, ``dmc``, ``rlbench``, ``small``, ``tiny``) with overrides."""
    if preset not in PRESETS:
        raise ValueError(f"Unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    return MWMConfig(preset=preset).replace(**PRESETS[preset]).replace(**overrides)


def parse_overrides(pairs: list[str]) -> dict:
    """``["mask_ratio=0.5"]`` -> ``{"mask_ratio": 0.5}``: values are read as Python literals, else kept as strings."""
    overrides = {}
    for pair in pairs:
        if "=" not in pair:
            raise ValueError(f"expected KEY=VALUE, got {pair!r}")
        key, value = pair.split("=", 1)
        try:
            overrides[key.strip()] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            overrides[key.strip()] = value
    return overrides
