"""DreamerV2's CNN image encoder and transposed-CNN image decoder (SPEC §9)."""

from __future__ import annotations

import torch
from torch import nn

from sb3_mwm.common.config import MWMConfig
from sb3_mwm.common.layers import init_dense


def _init_conv(layer: nn.Module) -> nn.Module:
    nn.init.xavier_uniform_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


class ConvEncoder(nn.Module):
    """4 convs, kernel 4, stride 2, ELU, depth x (1, 2, 4, 8): (B, T, C, 64, 64) in [-0.5, 0.5] -> (B, T, E)."""

    def __init__(self, config: MWMConfig):
        super().__init__()
        depth = config.cnn_depth
        layers: list[nn.Module] = []
        in_channels = 3
        for multiplier in (1, 2, 4, 8):
            layers += [_init_conv(nn.Conv2d(in_channels, depth * multiplier, 4, stride=2)), nn.ELU()]
            in_channels = depth * multiplier
        self.net = nn.Sequential(*layers)
        self.out_dim = 8 * depth * 2 * 2  # 64 -> 31 -> 14 -> 6 -> 2 (valid padding, as in DreamerV2)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        lead = images.shape[:-3]
        return self.net(images.reshape(-1, *images.shape[-3:])).reshape(*lead, self.out_dim)


class ConvDecoder(nn.Module):
    """Dense to 32*depth, then transposed convs with kernels 5, 5, 6, 6 and stride 2 back to 64x64x3.

    The negative log-likelihood of a unit-variance Gaussian on the pixels, summed over them, is the
    reconstruction loss (the pixel decoder trains the whole world model end to end).
    """

    def __init__(self, feature_size: int, config: MWMConfig):
        super().__init__()
        depth = config.cnn_depth
        self.depth = depth
        self.dense = init_dense(nn.Linear(feature_size, 32 * depth))
        channels = [32 * depth, 4 * depth, 2 * depth, depth, 3]
        layers: list[nn.Module] = []
        for i, kernel in enumerate((5, 5, 6, 6)):
            layers.append(_init_conv(nn.ConvTranspose2d(channels[i], channels[i + 1], kernel, stride=2)))
            if i < 3:
                layers.append(nn.ELU())
        self.net = nn.Sequential(*layers)

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        """(..., F) -> (..., 3, 64, 64) mean images in the [-0.5, 0.5] scale."""
        lead = feature.shape[:-1]
        x = self.dense(feature.reshape(-1, feature.shape[-1])).view(-1, 32 * self.depth, 1, 1)
        return self.net(x).view(*lead, 3, 64, 64)

    def loss(self, feature: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """(B, T) negative log-likelihoods (up to a constant) of the (B, T, C, H, W) target images."""
        return 0.5 * ((self(feature) - target) ** 2).sum((-3, -2, -1))


def scale_images(frames: torch.Tensor) -> torch.Tensor:
    """uint8 frames -> DreamerV2's ``/255 - 0.5`` scale."""
    return frames.float() / 255.0 - 0.5
