"""DreamerV2Policy: a CNN world model on pixels with the same RSSM and actor-critic as MWM."""

from __future__ import annotations

import torch

from sb3_mwm.common.policies import DreamerPolicy
from sb3_mwm.common.world_model import WorldModel
from sb3_mwm.dreamerv2.networks import ConvDecoder, ConvEncoder, ViTImageDecoder, ViTImageEncoder, scale_images


class DreamerV2Policy(DreamerPolicy):
    """DreamerV2 (Hafner et al., 2021) with the paper's larger networks: CNN encoder, pixel decoder.

    See :class:`~sb3_mwm.common.policies.DreamerPolicy` for the parameters.
    """

    def build_world_model(self) -> WorldModel:
        config = self.config
        if config.dreamer_encoder == "vit":  # DreamerV2 with ViT (appendix I, Figure 11c)
            encoder, decoder = ViTImageEncoder(config), ViTImageDecoder(config.feature_size, config)
        else:
            encoder, decoder = ConvEncoder(config), ConvDecoder(config.feature_size, config)
        return WorldModel(encoder, decoder, encoder.out_dim, self.action_dim, config)

    def compiled_module_types(self) -> tuple[type, ...]:
        return (ConvEncoder, ConvDecoder)

    def model_inputs(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        images = scale_images(frames)  # (B, T, C, H, W); the decoder reconstructs the same pixels
        return images, images

    @torch.no_grad()
    def decode_pixels(self, feature: torch.Tensor) -> torch.Tensor:
        """The pixel decoder's mean images, back in [0, 1]."""
        return (self.world_model.decoder(feature) + 0.5).clamp(0, 1)
