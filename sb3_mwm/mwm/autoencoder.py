"""The masked autoencoder with convolutional feature masking (paper §4.1 and appendix E.1)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from sb3_mwm.common.config import MWMConfig
from sb3_mwm.common.distributions import symlog
from sb3_mwm.common.layers import ViT, init_dense, init_output, sincos_2d

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class MaskedAutoencoder(nn.Module):
    """Conv stem -> random token masking -> ViT encoder -> ViT decoder -> pixel and reward heads.

    The reward head reads the last patch's pixel prediction (the authors' code) or the reward token's output
    (``config.ae_reward_input``).

    Frames are (B, C, H, W) uint8 (or float in [0, 255]); they are scaled to [0, 1] and standardised
    with ImageNet statistics on the model's device.

    :param config: sizes (``stem_channels``, ``ae_*``, ``mask_ratio``, ``patch_size``, ``image_size``).
    """

    def __init__(self, config: MWMConfig):
        super().__init__()
        self.config = config
        width, grid = config.ae_width, config.grid
        self.num_patches = grid * grid
        if config.mask_type == "pixel":
            # MAE's patchify stem: each 8x8 pixel patch is one token, so masking drops pixels (appendix B.1).
            self.stem = nn.Conv2d(3, width, config.patch_size, stride=config.patch_size)
            stem_grid = config.image_size // config.patch_size
        else:
            # Three 4x4 stride-2 convs with 'same' padding halve 64 -> 32 -> 16 -> 8, then 1x1 to the width.
            layers: list[nn.Module] = []
            in_channels = 3
            for channels in config.stem_channels:
                layers += [nn.Conv2d(in_channels, channels, 4, stride=2, padding=1), nn.ReLU()]
                in_channels = channels
            layers.append(nn.Conv2d(in_channels, width, 1))
            self.stem = nn.Sequential(*layers)
            stem_grid = config.image_size // 2 ** len(config.stem_channels)
        if stem_grid != grid:
            raise ValueError(
                f"the conv stem maps {config.image_size}px frames to a {stem_grid}x{stem_grid} grid, "
                f"but patch_size {config.patch_size} needs {grid}x{grid}"
            )
        patches, corner = sincos_2d(width, grid)
        self.register_buffer("pos", patches, persistent=False)  # (P, D)
        self.cls_token = nn.Parameter(torch.randn(1, 1, width) * 0.02)  # CLS position is zero
        self.encoder = ViT(width, config.ae_depth, config.ae_heads, config.mlp_ratio)

        dec = config.ae_decoder_width
        self.decoder_embed = init_dense(nn.Linear(width, dec))
        self.mask_token = nn.Parameter(torch.randn(1, 1, dec) * 0.02)
        dec_patches, dec_corner = sincos_2d(dec, grid)
        # Decoder positions: CLS zero, then the patches; the reward token gets the corner position.
        self.register_buffer("decoder_pos", torch.cat([torch.zeros(1, dec), dec_patches]), persistent=False)
        self.register_buffer("reward_pos", dec_corner, persistent=False)
        self.decoder = ViT(dec, config.ae_decoder_depth, config.ae_decoder_heads, config.mlp_ratio)
        self.pixel_head = init_dense(nn.Linear(dec, config.patch_size**2 * 3))
        reward_in = config.patch_size**2 * 3 if config.ae_reward_input == "last_patch" else dec
        self.reward_head = init_output(nn.Linear(reward_in, 1), 1.0) if config.ae_reward_head else None
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        # normalize() as one multiply-add: (x / 255 - mean) / std = x * scale + shift.
        self.register_buffer("scale", 1.0 / (255.0 * self.std), persistent=False)
        self.register_buffer("shift", -self.mean / self.std, persistent=False)

    def normalize(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) uint8 -> ImageNet-standardised float."""
        # One pass after the cast instead of three (on channels-last frames, whose innermost dimension is
        # the 3 channels, each broadcast pass was 3x slower still): equal to fp32 rounding.
        return torch.addcmul(self.shift, frames.to(self.scale.dtype), self.scale)

    def patchify(self, images: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) -> (B, P, patch*patch*C), row-major patches with channels last."""
        p, g = self.config.patch_size, self.config.grid
        return images.unflatten(2, (g, p)).unflatten(4, (g, p)).permute(0, 2, 4, 3, 5, 1).flatten(3).flatten(1, 2)

    def unpatchify(self, patches: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`patchify`: (B, P, patch*patch*C) -> (B, C, H, W)."""
        p, g = self.config.patch_size, self.config.grid
        x = patches.unflatten(1, (g, g)).unflatten(3, (p, p, 3))  # (B, g, g, p, p, C)
        return x.permute(0, 5, 1, 3, 2, 4).reshape(patches.shape[0], 3, g * p, g * p)

    def random_mask(self, batch: int, device, mask_ratio: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Independent per-frame masks: (B, kept) indices of kept tokens and (B, P) mask (1 = dropped)."""
        keep = int(self.num_patches * (1 - mask_ratio))
        noise = torch.rand(batch, self.num_patches, device=device)
        ids_keep = noise.argsort(1)[:, :keep]
        mask = torch.ones(batch, self.num_patches, device=device)
        mask.scatter_(1, ids_keep, 0.0)
        return ids_keep, mask

    def encode(self, frames: torch.Tensor, mask_ratio: float = 0.0) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(B, C, H, W) frames -> ((B, 1 + kept, D) tokens with CLS first, kept-token indices or None)."""
        # Channels-last input makes the convs run in oneDNN's native layout on CPU (the stem's forward +
        # backward 17-35 % faster, benchmarks/results/throughput.md) and the (B, P, D) tokens come out
        # contiguous. The weights keep their layout (checkpoints and optimiser states are unchanged);
        # uint8 is the cheapest tensor to reorder.
        frames = frames.contiguous(memory_format=torch.channels_last)
        x = self.stem(self.normalize(frames)).flatten(2).transpose(1, 2) + self.pos  # (B, P, D)
        ids_keep = None
        if mask_ratio > 0:
            ids_keep, _ = self.random_mask(x.shape[0], x.device, mask_ratio)
            x = torch.gather(x, 1, ids_keep.unsqueeze(-1).expand(-1, -1, x.shape[-1]))  # (B, kept, D)
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], 1)
        return self.encoder(x), ids_keep

    def decode(self, tokens: torch.Tensor, ids_keep: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Encoder tokens -> ((B, P, patch*patch*C) pixel predictions, (B,) symlog reward or None)."""
        x = self.decoder_embed(tokens)  # (B, 1 + kept, D')
        batch, dim = x.shape[0], x.shape[-1]
        if ids_keep is not None:
            # Every dropped position gets the learned mask token; kept tokens go back to their slots.
            full = self.mask_token.to(x.dtype).expand(batch, self.num_patches, dim).clone()  # x is bf16 under amp
            full = full.scatter(1, ids_keep.unsqueeze(-1).expand(-1, -1, dim), x[:, 1:])
            x = torch.cat([x[:, :1], full], 1)
        x = x + self.decoder_pos
        if self.reward_head is not None:
            # The reward token is the same mask token, told apart by its corner position.
            x = torch.cat([x, (self.mask_token + self.reward_pos).to(x.dtype).expand(batch, 1, dim)], 1)
        x = self.decoder(x)
        pixels = self.pixel_head(x[:, 1 : 1 + self.num_patches])
        reward = None
        if self.reward_head is not None:
            # config.ae_reward_input: the last patch's pixel prediction (the authors' code) or the reward token.
            reward_in = pixels[:, -1] if self.config.ae_reward_input == "last_patch" else x[:, -1]
            reward = self.reward_head(reward_in).squeeze(-1)
        return pixels, reward

    def loss(self, frames: torch.Tensor, reward: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Paper eq. 13: MSE on normalised pixels over all patches + symlog reward MSE."""
        tokens, ids_keep = self.encode(frames, self.config.mask_ratio)
        pixels, reward_pred = self.decode(tokens, ids_keep)
        target = self.patchify(self.normalize(frames))
        pixel_loss = F.mse_loss(pixels, target)
        loss = pixel_loss
        metrics = {"ae_pixel_loss": pixel_loss.detach()}
        if reward_pred is not None:
            reward_loss = F.mse_loss(reward_pred, symlog(reward.to(reward_pred.dtype)))
            loss = loss + self.config.ae_reward_scale * reward_loss
            metrics["ae_reward_loss"] = reward_loss.detach()
        metrics["ae_loss"] = loss.detach()
        return loss, metrics

    @torch.no_grad()
    def features(self, frames: torch.Tensor) -> torch.Tensor:
        """z^{c,0}: unmasked encoder output, (B, 1 + P, D) with CLS first, detached."""
        return self.encode(frames, 0.0)[0]

    @torch.no_grad()
    def reconstruct(self, frames: torch.Tensor, mask_ratio: float | None = None) -> dict[str, torch.Tensor]:
        """Masked input and reconstruction as (B, C, H, W) images in [0, 1], for visualisation."""
        ratio = self.config.mask_ratio if mask_ratio is None else mask_ratio
        tokens, ids_keep = self.encode(frames, ratio)
        pixels, _ = self.decode(tokens, ids_keep)
        return {
            "reconstruction": self.denormalize(self.unpatchify(pixels)),
            "mask": self._mask_image(frames.shape[0], ids_keep, frames.device),
        }

    def decode_features(self, tokens: torch.Tensor) -> torch.Tensor:
        """Pixels in [0, 1] from (B, 1 + P, D) unmasked tokens, e.g. the world model's predictions."""
        pixels, _ = self.decode(tokens, None)
        return self.denormalize(self.unpatchify(pixels))

    def denormalize(self, images: torch.Tensor) -> torch.Tensor:
        """ImageNet-standardised (B, C, H, W) -> [0, 1]."""
        return (images * self.std + self.mean).clamp(0, 1)

    def _mask_image(self, batch: int, ids_keep: torch.Tensor | None, device) -> torch.Tensor:
        kept = torch.ones(batch, self.num_patches, device=device)
        if ids_keep is not None:
            kept = torch.zeros(batch, self.num_patches, device=device).scatter(1, ids_keep, 1.0)
        g, p = self.config.grid, self.config.patch_size
        return kept.view(batch, 1, g, 1, g, 1).expand(-1, 1, -1, p, -1, p).reshape(batch, 1, g * p, g * p)
