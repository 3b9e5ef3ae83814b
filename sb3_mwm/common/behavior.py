"""DreamerV2's actor-critic, learned in imagination (paper eqs. 10-12)."""

from __future__ import annotations

import contextlib
import math

import torch
from torch import nn

from sb3_mwm.common.config import MWMConfig
from sb3_mwm.common.distributions import TruncatedNormal
from sb3_mwm.common.layers import MLP
from sb3_mwm.common.rssm import State
from sb3_mwm.common.world_model import WorldModel


def lambda_return(
    reward: torch.Tensor, value: torch.Tensor, discount: torch.Tensor, bootstrap: torch.Tensor, lambda_: float
) -> torch.Tensor:
    """TD(lambda) targets (paper eq. 11), computed backwards in time.

    ``V_t = r_t + g_t * ((1 - lambda) * v_{t+1} + lambda * V_{t+1})`` with ``V_H = bootstrap``
    standing in at the last step. All inputs are (H, ...); ``bootstrap`` is (...). Returns (H, ...).
    """
    next_value = torch.cat([value[1:], bootstrap[None]], 0)
    inputs = reward + discount * next_value * (1 - lambda_)
    returns, last = [], bootstrap
    for t in reversed(range(reward.shape[0])):
        last = inputs[t] + discount[t] * lambda_ * last
        returns.append(last)
    return torch.stack(returns[::-1], 0)


class Actor(nn.Module):
    """MLP policy with a truncated normal on [-1, 1]: mean tanh(out), std in [min_std, max_std] (MWM) or
    (min_std, min_std + 2) (DreamerV2's form, ``config.actor_std_form``)."""

    def __init__(self, feature: int, action_dim: int, config: MWMConfig):
        super().__init__()
        self.net = MLP(feature, 2 * action_dim, config.units, config.mlp_layers)
        # The authors' two output layers, mean and std, as one: the mean's rows initialised at
        # config.head_out_scale, the std's at Keras' Glorot default, each with its own fan (units, action_dim).
        out = self.net.out
        with torch.no_grad():
            for rows, scale in ((slice(0, action_dim), config.head_out_scale), (slice(action_dim, None), 1.0)):
                limit = math.sqrt(3.0 * scale / ((out.in_features + action_dim) / 2))
                out.weight[rows].uniform_(-limit, limit)
        self.min_std, self.max_std = config.actor_min_std, config.actor_max_std
        self.dreamerv2 = config.actor_std_form == "dreamerv2"

    def forward(self, feature: torch.Tensor) -> TruncatedNormal:
        mean, std = self.net(feature).chunk(2, -1)
        if self.dreamerv2:
            std = 2.0 * torch.sigmoid(std / 2.0) + self.min_std
        else:
            std = (self.max_std - self.min_std) * torch.sigmoid(std) + self.min_std
        return TruncatedNormal(torch.tanh(mean), std, -1.0, 1.0, clip=1e-6 if self.dreamerv2 else 0.0)


class Critic(nn.Module):
    """MLP state-value function."""

    def __init__(self, feature: int, config: MWMConfig):
        super().__init__()
        self.net = MLP(feature, 1, config.units, config.mlp_layers, config.head_out_scale)

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        return self.net(feature).squeeze(-1)


class RewardNormalizer(nn.Module):
    """Divides rewards by a running mean of their magnitude (the authors' ``StreamNorm``, init 1)."""

    def __init__(self, momentum: float | None, eps: float = 1e-8):
        super().__init__()
        self.momentum, self.eps = momentum, eps
        self.register_buffer("magnitude", torch.ones(()))

    def forward(self, reward: torch.Tensor) -> torch.Tensor:
        if self.momentum is None:
            return reward
        with torch.no_grad():
            # A non-finite batch (an update about to be skipped) leaves the running magnitude as it was.
            new = self.momentum * self.magnitude + (1 - self.momentum) * reward.abs().mean().float()
            self.magnitude.copy_(torch.where(torch.isfinite(new), new, self.magnitude))
        return reward / (self.magnitude + self.eps)


@contextlib.contextmanager
def frozen(*modules: nn.Module):
    """Stop parameter gradients of ``modules`` (activations still carry gradients through them)."""
    params = [p for m in modules for p in m.parameters() if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


class ActorCritic(nn.Module):
    """Actor, critic and hard-copied target critic, trained on imagined rollouts of a world model."""

    def __init__(self, feature: int, action_dim: int, config: MWMConfig):
        super().__init__()
        self.config = config
        self.action_dim = action_dim
        self.actor = Actor(feature, action_dim, config)
        self.critic = Critic(feature, config)
        # Initialised on its own, as the authors' (used by the first update, then a copy of the critic).
        self.target_critic = Critic(feature, config).requires_grad_(False)
        self.reward_normalizer = RewardNormalizer(config.reward_norm_momentum)
        self.critic_updates = 0  # a host counter (saved as extra state): no device sync to read it

    def get_extra_state(self) -> dict:
        """The target-update counter, saved with the state dict."""
        return {"critic_updates": self.critic_updates}

    def set_extra_state(self, state: dict) -> None:
        """Restore :meth:`get_extra_state`."""
        self.critic_updates = int(state["critic_updates"])

    def imagine(self, world_model: WorldModel, start: State, horizon: int) -> dict[str, torch.Tensor]:
        """Roll the prior forward ``horizon`` steps with the actor from (N, ...) start states.

        Returns (H+1, N, ...) features and actions (action[0] is zero: none led to the start) and
        the (H, N) entropies of the policies that chose actions 1..H.
        """
        state = start
        features = [world_model.rssm.feature(state)]
        actions = [features[0].new_zeros(features[0].shape[0], self.action_dim, dtype=torch.float32)]
        entropies = []
        layers = world_model.rssm.loop_layers(features[0].device.type)
        for _ in range(horizon):
            policy = self.actor(features[-1].detach())  # the policy sees sg(features): eq. 12
            action = policy.rsample()
            state = world_model.rssm.img_step(state, action, layers=layers)
            features.append(world_model.rssm.feature(state))
            actions.append(action)
            entropies.append(policy.entropy())
        return {
            "feature": torch.stack(features),
            "action": torch.stack(actions),
            "entropy": torch.stack(entropies),
        }

    def update_target(self) -> None:
        """Hard-copy the critic into the target every ``target_update_every`` updates, the first after the first
        update (which used the target's own initial weights)."""
        if self.critic_updates % self.config.target_update_every == 0:
            self.target_critic.load_state_dict(self.critic.state_dict())
        self.critic_updates += 1

    def losses(
        self, world_model: WorldModel, start: State, is_terminal: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Actor loss (eq. 12) and critic loss (eq. 10) from (N, ...) detached start states.

        The world model's parameters receive no gradient; the dynamics still pass gradients from the
        lambda-returns back to the actions (``actor_grad: dynamics``).
        """
        config = self.config
        with frozen(world_model):  # the target critic never requires grad; the critic is not in this graph
            seq = self.imagine(world_model, start, config.horizon)
            feature = seq["feature"]  # (H+1, N, F)
            reward = self.reward_normalizer(world_model.reward(feature))  # (H+1, N)
            discount = world_model.discount(feature)
            if discount is None:
                discount = torch.full_like(reward, config.gamma)
            else:
                discount = config.gamma * discount
                if is_terminal is not None:  # the start state's true continuation
                    discount = torch.cat([config.gamma * (1.0 - is_terminal.to(discount.dtype))[None], discount[1:]])
            value = self.target_critic(feature)  # (H+1, N)
            target = lambda_return(reward[:-1], value[:-1], discount[:-1], value[-1], config.lambda_)  # (H, N)
            weight = torch.cumprod(torch.cat([torch.ones_like(discount[:1]), discount[:-1]], 0), 0).detach()
            objective = target[1:] + config.actor_entropy * seq["entropy"][:-1]  # states 0..H-2
            actor_loss = -(weight[:-2] * objective).mean()
        critic_value = self.critic(feature[:-1].detach())
        # The authors' MSEDist: the squared error; DreamerV2's unit Gaussian (eq. 10): half of it.
        factor = 0.5 if config.critic_dist == "gaussian" else 1.0
        critic_loss = (weight[:-1] * factor * (critic_value - target.detach()) ** 2).mean()
        metrics = {
            "actor_loss": actor_loss.detach(),
            "critic_loss": critic_loss.detach(),
            "actor_entropy": seq["entropy"].mean().detach(),
            "imagined_reward": reward.mean().detach(),
            "imagined_return": target[0].mean().detach(),
            "critic_value": critic_value.mean().detach(),
            "reward_magnitude": self.reward_normalizer.magnitude.detach().clone(),
        }
        return actor_loss, critic_loss, metrics
