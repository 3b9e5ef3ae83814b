"""MWMPolicy: the masked autoencoder on top of the shared world model and actor-critic."""

from __future__ import annotations

import torch

from sb3_mwm.common.optim import ModuleOptimizer
from sb3_mwm.common.policies import DreamerPolicy
from sb3_mwm.common.token_vit import FeatureDecoder, FeatureEncoder
from sb3_mwm.common.world_model import WorldModel
from sb3_mwm.mwm.autoencoder import MaskedAutoencoder


class MWMPolicy(DreamerPolicy):
    """Masked autoencoder, latent dynamics model over its features, actor, critic, target critic.

    The world model reads the *current* autoencoder's unmasked, detached features ``z^{c,0}``
    (B, 65, 256) and reconstructs them; the autoencoder learns only from its own loss (eq. 13).
    See :class:`~sb3_mwm.common.policies.DreamerPolicy` for the parameters.
    """

    def build_world_model(self) -> WorldModel:
        config = self.config
        self.autoencoder = MaskedAutoencoder(config)
        tokens = 1 if config.wm_input == "cls" else 1 + config.grid**2  # CLS only (appendix I) or all 65
        encoder = FeatureEncoder(config, tokens)
        decoder = FeatureDecoder(config.feature_size, config, tokens)
        return WorldModel(encoder, decoder, encoder.out_dim, self.action_dim, config)

    def build_optimizers(self) -> None:
        super().build_optimizers()
        config = self.config
        if config.freeze_autoencoder:
            self.autoencoder.requires_grad_(False)
            self.ae_optimizer = None
            return
        self.ae_optimizer = ModuleOptimizer(
            "ae",
            [self.autoencoder],
            config.ae_lr,
            eps=config.adam_eps,
            eps_hat=config.adam_eps_hat,
            clip=config.grad_clip,
            weight_decay=config.ae_weight_decay,
            decay_all=True,
            warmup=config.ae_warmup,
            grad_scaling=config.amp == "fp16",
        )

    def optimizer_names(self) -> list[str]:
        names = super().optimizer_names()
        return names if self.config.freeze_autoencoder else ["ae_optimizer", *names]

    def transfer_autoencoder(self, state_dict: dict) -> None:
        """Load autoencoder weights (``autoencoder.*`` keys of another MWM policy's state dict)."""
        weights = {k.removeprefix("autoencoder."): v for k, v in state_dict.items() if k.startswith("autoencoder.")}
        if not weights:
            raise ValueError("The source model has no autoencoder (is it an MWM model?)")
        try:
            self.autoencoder.load_state_dict(weights)
        except RuntimeError as error:
            raise ValueError(f"The source autoencoder does not match this model's AE sizes: {error}") from error

    def model_inputs(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        lead = frames.shape[:2]
        with torch.no_grad(), self.autocast():
            # In the autocast dtype under amp: the token encoder reads them as they are and the loss
            # forms its fp32 differences from them (an fp32 copy here cost two passes over them).
            tokens = self.autoencoder.features(frames.flatten(0, 1))  # (B*T, N, D), detached
        tokens = tokens.view(*lead, *tokens.shape[1:])
        if self.config.wm_input == "cls":
            tokens = tokens[..., :1, :]  # (B, T, 1, D)
        return tokens, tokens

    @torch.no_grad()
    def decode_pixels(self, feature: torch.Tensor) -> torch.Tensor:
        """Predicted z^{c,0} tokens decoded through the autoencoder's decoder (appendix E.2)."""
        if self.config.wm_input == "cls":
            raise ValueError(
                "A CLS-only world model predicts no patch tokens, so its predictions cannot be decoded to pixels"
            )
        tokens = self.world_model.decoder(feature)  # (..., N, D)
        lead = tokens.shape[:-2]
        images = self.autoencoder.decode_features(tokens.reshape(-1, *tokens.shape[-2:]))
        return images.view(*lead, *images.shape[1:])

    def autoencoder_update(self, frames: torch.Tensor, reward: torch.Tensor) -> dict[str, torch.Tensor]:
        """One AE step on (B, C, H, W) uint8 frames and their (B,) rewards (eq. 13)."""
        if self.ae_optimizer is None:
            raise RuntimeError("The autoencoder is frozen (freeze_autoencoder=True)")
        with self.autocast():
            loss, metrics = self.autoencoder.loss(frames, reward)
        metrics.update(self.ae_optimizer.step(loss))
        return metrics
