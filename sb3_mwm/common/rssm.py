"""DreamerV2's recurrent state-space model with discrete latents."""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from sb3_mwm.common.deferred import StepwiseLinear
from sb3_mwm.common.distributions import categorical_kl, one_hot_mode, sample_one_hot_straight_through
from sb3_mwm.common.layers import autocast_dtype, init_dense

# MWM's per-element KL clip from above (the authors' agent.py `loss`).
KL_CLIP = 100.0
# A model state is a dict of tensors: deter (..., deter), stoch (..., S*K) one-hot, logits (..., S, K).
State = dict[str, torch.Tensor]
# The RSSM's dense layers by name, as modules or as :class:`StepwiseLinear` for one loop.
Dense = dict[str, Callable[[torch.Tensor], torch.Tensor]]


class LayerNormGRUCell(nn.Module):
    """DreamerV2's GRU: one dense layer (with a bias, as Keras' ``Dense``) on [x, h], LayerNorm, update gate
    biased by -1."""

    def __init__(self, in_dim: int, size: int, update_bias: float = -1.0):
        super().__init__()
        self.size, self.update_bias = size, update_bias
        self.layer = init_dense(nn.Linear(in_dim + size, 3 * size))
        self.norm = nn.LayerNorm(3 * size, eps=1e-3)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # Weights saved by sb3-mwm 0.1 have no GRU bias: a zero bias computes what they computed.
        key = prefix + "layer.bias"
        if prefix + "layer.weight" in state_dict and key not in state_dict:
            state_dict[key] = torch.zeros_like(self.layer.bias)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(
        self, x: torch.Tensor, h: torch.Tensor, layer: Callable[[torch.Tensor], torch.Tensor] | None = None
    ) -> torch.Tensor:
        """Next state from input ``x`` and state ``h``; ``layer`` stands in for ``self.layer`` (a loop's)."""
        parts = self.norm((layer or self.layer)(torch.cat([x, h], -1)))
        reset, cand, update = parts.split(self.size, -1)
        cand = torch.tanh(torch.sigmoid(reset) * cand)
        update = torch.sigmoid(update + self.update_bias)
        return update * cand + (1 - update) * h


class RSSM(nn.Module):
    """Recurrent state-space model: deterministic GRU path plus S categorical variables of K classes.

    ``img_step`` is the prior p(s_t | s_{t-1}, a_{t-1}); ``obs_step`` the posterior
    q(s_t | s_{t-1}, a_{t-1}, e_t) from an observation embedding e_t. States reset to zeros where
    ``is_first`` is set.

    :param embed_dim: size E of the observation embedding.
    :param action_dim: size A of the action.
    :param deter: GRU state size.
    :param hidden: width of the input and output layers.
    :param stoch: number S of categorical variables.
    :param classes: classes K per variable.
    :param img_in_activation: ELU after the prior's input layer (DreamerV2: yes; MWM's code: no).

    ``observe`` and ``imagine`` run the dense layers as :class:`StepwiseLinear` (one weight-gradient
    product per loop instead of one per step, weights cast once under autocast);
    ``deferred_weight_grads = False`` (set when compiling) runs the modules themselves.

    Under autocast, ``observe`` keeps the states in the autocast dtype, as the
    authors' mixed-precision policy does (their ``RSSM.initial`` uses the compute dtype); the steps
    keep whatever dtype their input state has. Distributions and losses are formed in fp32.
    """

    def __init__(
        self,
        embed_dim: int,
        action_dim: int,
        deter: int = 1024,
        hidden: int = 1024,
        stoch: int = 32,
        classes: int = 32,
        img_in_activation: bool = False,
    ):
        super().__init__()
        self.deter, self.stoch, self.classes = deter, stoch, classes
        self.img_in = init_dense(nn.Linear(stoch * classes + action_dim, hidden))
        self.img_in_act = nn.ELU() if img_in_activation else nn.Identity()
        self.gru = LayerNormGRUCell(hidden, deter)
        self.img_out = nn.Sequential(init_dense(nn.Linear(deter, hidden)), nn.ELU())
        self.prior_logits = init_dense(nn.Linear(hidden, stoch * classes))
        self.obs_out = nn.Sequential(init_dense(nn.Linear(deter + embed_dim, hidden)), nn.ELU())
        self.post_logits = init_dense(nn.Linear(hidden, stoch * classes))
        # The steps call img_out[0] / obs_out[0] through `layers` and apply the ELU themselves; the
        # Sequentials stay for their state-dict keys (img_out.0.weight, ...), which checkpoints hold.
        self.deferred_weight_grads = True

    def dense_layers(self) -> Dense:
        """The dense layers by name, as the modules themselves."""
        return {
            "img_in": self.img_in,
            "gru": self.gru.layer,
            "img_out": self.img_out[0],
            "prior_logits": self.prior_logits,
            "obs_out": self.obs_out[0],
            "post_logits": self.post_logits,
        }

    def loop_layers(self, device_type: str) -> Dense:
        """The dense layers for one loop over time steps: :class:`StepwiseLinear` unless turned off.

        Build them just before the loop (after any optimiser step) and pass them to every step.
        """
        layers = self.dense_layers()
        if not self.deferred_weight_grads:
            return layers
        return {name: StepwiseLinear(layer, device_type) for name, layer in layers.items()}

    @property
    def feature_size(self) -> int:
        """F = S*K + deter."""
        return self.stoch * self.classes + self.deter

    def initial(self, batch: int, device: torch.device | str, dtype=torch.float32) -> State:
        """The all-zero start state of ``batch`` sequences."""
        return {
            "deter": torch.zeros(batch, self.deter, device=device, dtype=dtype),
            "stoch": torch.zeros(batch, self.stoch * self.classes, device=device, dtype=dtype),
            "logits": torch.zeros(batch, self.stoch, self.classes, device=device, dtype=dtype),
        }

    def feature(self, state: State) -> torch.Tensor:
        """concat(stoch, deter): (..., F)."""
        return torch.cat([state["stoch"], state["deter"]], -1)

    def _stochastic(self, logits: torch.Tensor, sample: bool) -> torch.Tensor:
        logits = logits.unflatten(-1, (self.stoch, self.classes))  # (B, S, K)
        one_hot = sample_one_hot_straight_through(logits) if sample else one_hot_mode(logits)
        return logits, one_hot.flatten(-2)

    def img_step(self, state: State, action: torch.Tensor, sample: bool = True, layers: Dense | None = None) -> State:
        """Prior step: (B, ...) state and (B, A) action -> next (B, ...) state.

        ``layers``: a loop's :meth:`loop_layers` (default: the modules).
        """
        layers = layers or self.dense_layers()
        x = self.img_in_act(layers["img_in"](torch.cat([state["stoch"], action.to(state["stoch"].dtype)], -1)))
        deter = self.gru(x, state["deter"], layers["gru"])
        logits, stoch = self._stochastic(layers["prior_logits"](F.elu(layers["img_out"](deter))), sample)
        return {"deter": deter, "stoch": stoch, "logits": logits}

    def obs_step(
        self,
        state: State,
        action: torch.Tensor,
        embed: torch.Tensor,
        is_first: torch.Tensor,
        sample: bool = True,
        layers: Dense | None = None,
    ) -> tuple[State, State]:
        """Posterior step: returns (posterior, prior), each a (B, ...) state (``layers`` as in img_step)."""
        layers = layers or self.dense_layers()
        keep = (1.0 - is_first.to(state["deter"].dtype)).unsqueeze(-1)  # (B, 1): zero the state at episode starts
        state = {key: value * (keep if value.ndim == 2 else keep.unsqueeze(-1)) for key, value in state.items()}
        prior = self.img_step(state, action * keep, sample, layers)
        hidden = F.elu(layers["obs_out"](torch.cat([prior["deter"], embed], -1)))
        logits, stoch = self._stochastic(layers["post_logits"](hidden), sample)
        return {"deter": prior["deter"], "stoch": stoch, "logits": logits}, prior

    def observe(
        self, embed: torch.Tensor, action: torch.Tensor, is_first: torch.Tensor, state: State | None = None
    ) -> tuple[State, State]:
        """Filter (B, T, E) embeddings, (B, T, A) previous actions and (B, T) flags -> (B, T, ...) states."""
        # Under bf16 autocast, fp32 states made every step cast the GRU state to bf16 for its products
        # and run the gate arithmetic, concatenations and their gradients at twice the memory traffic.
        dtype = autocast_dtype(embed.device.type) or embed.dtype
        if state is None:
            state = self.initial(embed.shape[0], embed.device, dtype)
        else:
            state = {key: value.to(dtype) for key, value in state.items()}
        posts, priors = [], []
        layers = self.loop_layers(embed.device.type)
        for t in range(embed.shape[1]):
            state, prior = self.obs_step(state, action[:, t], embed[:, t], is_first[:, t], layers=layers)
            posts.append(state)
            priors.append(prior)
        return _stack(posts), _stack(priors)

    def imagine(self, action: torch.Tensor, state: State) -> State:
        """Open-loop prediction: (B, T, A) actions from a (B, ...) state -> (B, T, ...) prior states."""
        priors = []
        layers = self.loop_layers(action.device.type)
        for t in range(action.shape[1]):
            state = self.img_step(state, action[:, t], layers=layers)
            priors.append(state)
        return _stack(priors)

    def kl_loss(
        self, post: State, prior: State, balance: float, scale: float, free: float, per_element: bool
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Balanced KL (paper eq. 14's beta term) -> (loss, mean KL value).

        ``balance`` of the gradient trains the prior towards sg(posterior), the rest regularises the
        posterior towards sg(prior). Free bits clip each (b, t) value (MWM, also above at 100 as the
        authors' ``tf.clip_by_value(kl * scale, minloss, 100)``) or the mean (DreamerV2, no upper clip).
        """
        post_logits, prior_logits = post["logits"].float(), prior["logits"].float()
        value = categorical_kl(post_logits, prior_logits)  # (B, T)
        prior_term = categorical_kl(post_logits.detach(), prior_logits)
        post_term = categorical_kl(post_logits, prior_logits.detach())
        loss = balance * prior_term + (1 - balance) * post_term
        if per_element:
            loss = torch.clamp(scale * loss, min=free, max=KL_CLIP).mean()
        else:
            loss = scale * torch.clamp(loss.mean(), min=free)
        return loss, value.mean()


def _stack(states: list[State]) -> State:
    return {key: torch.stack([s[key] for s in states], 1) for key in states[0]}


def flatten_state(state: State) -> State:
    """(B, T, ...) -> (B*T, ...) states."""
    return {key: value.flatten(0, 1) for key, value in state.items()}
