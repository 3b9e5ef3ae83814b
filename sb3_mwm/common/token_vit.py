"""ViTs over tokens: MWM's world-model encoder/decoder of AE tokens (appendix E.2), reused by DreamerV2-ViT."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from sb3_mwm.common.config import MWMConfig
from sb3_mwm.common.layers import ViT, init_dense, sincos_2d


def _token_positions(width: int, grid: int) -> torch.Tensor:
    # Token order follows the autoencoder's z^{c,0}: CLS first, then the 64 grid tokens. The authors
    # move CLS to the end and give it the corner position; with full attention the order is moot,
    # so CLS keeps its slot and takes the corner position.
    patches, corner = sincos_2d(width, grid)
    return torch.cat([corner[None], patches])  # (1 + P, D)


class FeatureEncoder(nn.Module):
    """Linear 256 -> 128, sin-cos positions, 2 ViT blocks, mean-pooled: (B, T, N, D) -> (B, T, E).

    ``in_dim``, ``width``, ``depth``, ``heads`` and ``positions`` default to the world model's (``wm_*``).
    """

    def __init__(
        self,
        config: MWMConfig,
        tokens: int | None = None,
        *,
        in_dim: int | None = None,
        width: int | None = None,
        depth: int | None = None,
        heads: int | None = None,
        positions: torch.Tensor | None = None,
    ):
        super().__init__()
        tokens = 1 + config.grid**2 if tokens is None else tokens
        width = width or config.wm_width
        self.embed = init_dense(nn.Linear(in_dim or config.ae_width, width))
        positions = _token_positions(width, config.grid)[:tokens] if positions is None else positions
        self.register_buffer("pos", positions, persistent=False)
        self.vit = ViT(width, depth or config.wm_depth, heads or config.wm_heads, config.mlp_ratio)
        self.out_dim = width

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        lead = tokens.shape[:-2]
        x = self.embed(tokens.flatten(0, len(lead) - 1)) + self.pos  # (B*T, N, E)
        return self.vit(x).mean(1).view(*lead, self.out_dim)


class FeatureDecoder(nn.Module):
    """The RSSM feature as one token plus N mask tokens through 2 ViT blocks, predicting z^{c,0}.

    Loss: squared error summed over the 256 channels, averaged over the N tokens (the authors'
    ``MSEDist(..., 1, "sum")``).
    """

    def __init__(
        self,
        feature_size: int,
        config: MWMConfig,
        tokens: int | None = None,
        *,
        width: int | None = None,
        depth: int | None = None,
        heads: int | None = None,
        out_dim: int | None = None,
        positions: torch.Tensor | None = None,
    ):
        super().__init__()
        width = width or config.wm_width
        self.tokens = 1 + config.grid**2 if tokens is None else tokens
        self.feature_in = init_dense(nn.Linear(feature_size, width))
        self.mask_token = nn.Parameter(torch.randn(1, 1, width) * 0.02)
        positions = _token_positions(width, config.grid)[: self.tokens] if positions is None else positions
        # Slot 0 (the feature token) has a zero position.
        self.register_buffer("pos", torch.cat([torch.zeros(1, width), positions]), persistent=False)
        self.vit = ViT(width, depth or config.wm_decoder_depth, heads or config.wm_decoder_heads, config.mlp_ratio)
        self.out = init_dense(nn.Linear(width, out_dim or config.ae_width))

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        """(..., F) -> (..., N, D) predicted tokens."""
        lead = feature.shape[:-1]
        x = self.feature_in(feature.reshape(-1, feature.shape[-1]))[:, None]  # (B*T, 1, E)
        # The same values as cat([x, mask_token.expand(B*T, N, E)]) + pos, but the positions are added
        # before the batch expand: the mask token's gradient is then a sum over the batch dimension of
        # the (strided) cat gradient, not over (batch, tokens) at once, which PyTorch's CPU reduction
        # does 20x slower (61 vs 3 ms at the paper's 2 500 x 65 x 128 in fp32).
        masks = (self.mask_token[0] + self.pos[1:]).expand(x.shape[0], -1, -1)  # (B*T, N, E)
        x = torch.cat([x + self.pos[:1], masks], 1)
        return self.out(self.vit(x)[:, 1:]).view(*lead, self.tokens, -1)

    def loss(self, feature: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """(B, T) squared errors against the detached (B, T, N, D) targets."""
        # mse_loss: one fused kernel each way instead of sub, pow, and their backward (same values). A
        # custom function keeping the fp32 difference for a one-pass backward was slower (123 vs 94 ms at
        # the paper's 50 x 50 x 65 x 256, bf16 targets): it adds a pass to the forward.
        return F.mse_loss(self(feature).float(), target.float(), reduction="none").sum(-1).mean(-1)
