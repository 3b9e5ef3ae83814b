"""A DreamerV2-style world model with pluggable encoder and reconstruction decoder.

MWM plugs in a ViT over the autoencoder's tokens (and reconstructs those tokens); DreamerV2 plugs
in a CNN over pixels (and reconstructs pixels). The RSSM, reward and discount heads and the loss
(paper eq. 14) are the same code for both.
"""

from __future__ import annotations

from typing import Protocol

import torch
import torch.nn.functional as F
from torch import nn

from sb3_mwm.common.config import MWMConfig
from sb3_mwm.common.distributions import symexp, symlog
from sb3_mwm.common.layers import MLP
from sb3_mwm.common.rssm import RSSM, State


class ReconstructionDecoder(Protocol):
    """What a world model needs from its decoder."""

    def loss(self, feature: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """(B, T, F) features and (B, T, ...) targets -> (B, T) negative log-likelihoods."""


class WorldModel(nn.Module):
    """Encoder -> RSSM -> {reconstruction decoder, reward head, optional discount head}.

    :param encoder: maps (B, T, ...) inputs to (B, T, E) embeddings.
    :param decoder: a :class:`ReconstructionDecoder` of the targets from (B, T, F) features.
    :param embed_dim: E.
    :param action_dim: A.
    :param config: sizes and loss settings.
    """

    def __init__(self, encoder: nn.Module, decoder: nn.Module, embed_dim: int, action_dim: int, config: MWMConfig):
        super().__init__()
        self.config = config
        self.encoder = encoder
        self.decoder = decoder
        self.rssm = RSSM(
            embed_dim,
            action_dim,
            deter=config.deter,
            hidden=config.hidden,
            stoch=config.stoch,
            classes=config.classes,
            img_in_activation=config.img_in_activation,
        )
        feature = self.rssm.feature_size
        head = {"units": config.units, "layers": config.mlp_layers, "out_scale": config.head_out_scale}
        self.reward_head = MLP(feature, 1, **head)
        self.discount_head = MLP(feature, 1, **head) if config.discount_head else None

    def reward(self, feature: torch.Tensor) -> torch.Tensor:
        """Predicted reward (the head's mode: symexp of its output for the symlog head): (...) from (..., F)."""
        out = self.reward_head(feature).squeeze(-1)
        return out if self.config.reward_dist == "gaussian" else symexp(out)

    def discount(self, feature: torch.Tensor) -> torch.Tensor | None:
        """Probability that the episode continues, or ``None`` without a discount head."""
        if self.discount_head is None:
            return None
        return torch.sigmoid(self.discount_head(feature).squeeze(-1))

    def loss(
        self,
        inputs: torch.Tensor,
        target: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        is_first: torch.Tensor,
        is_terminal: torch.Tensor,
        state: State | None = None,
    ) -> tuple[torch.Tensor, State, dict[str, torch.Tensor]]:
        """Paper eq. 14 on a (B, T) batch -> (loss, posterior states, metrics); the metrics' terms are unweighted."""
        config = self.config
        embed = self.encoder(inputs)  # (B, T, E)
        post, prior = self.rssm.observe(embed, action, is_first, state)
        feature = self.rssm.feature(post)  # (B, T, F)
        kl_loss, kl_value = self.rssm.kl_loss(
            post, prior, config.kl_balance, config.kl_scale, config.free_bits, config.free_bits_per_element
        )
        reconstruction = self.decoder.loss(feature, target).mean()
        reward_pred = self.reward_head(feature).squeeze(-1)  # the heads' outputs are fp32
        if config.reward_dist == "gaussian":  # DreamerV2: -log N(r; pred, 1) up to a constant
            reward_loss = 0.5 * F.mse_loss(reward_pred, reward)
        else:  # MWM: squared error in symlog space
            reward_loss = F.mse_loss(reward_pred, symlog(reward))
        loss = kl_loss + config.reconstruction_scale * reconstruction + config.reward_scale * reward_loss
        metrics = {
            "model_loss": loss.detach(),
            "kl_loss": kl_loss.detach(),
            "kl": kl_value.detach(),
            "reconstruction_loss": reconstruction.detach(),
            "reward_loss": reward_loss.detach(),
            "prior_entropy": _entropy(prior["logits"]).detach(),
            "post_entropy": _entropy(post["logits"]).detach(),
        }
        if self.discount_head is not None:
            continues = 1.0 - is_terminal.float()
            discount_loss = F.binary_cross_entropy_with_logits(self.discount_head(feature).squeeze(-1), continues)
            loss = loss + config.discount_scale * discount_loss
            metrics["discount_loss"] = discount_loss.detach()
            metrics["model_loss"] = loss.detach()
        return loss, post, metrics


def _entropy(logits: torch.Tensor) -> torch.Tensor:
    log_p = torch.log_softmax(logits.float(), -1)
    return -(log_p.exp() * log_p).sum((-2, -1)).mean()
