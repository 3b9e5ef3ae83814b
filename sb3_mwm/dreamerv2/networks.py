"""DreamerV2's CNN image encoder and transposed-CNN image decoder (the paper's baseline, with larger networks)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from sb3_mwm.common.config import MWMConfig
from sb3_mwm.common.layers import autocast_dtype, init_dense, sincos_2d
from sb3_mwm.common.token_vit import FeatureDecoder, FeatureEncoder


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
        # Channels-last input: oneDNN's native layout on CPU, the forward + backward ~9 % (fp32) to ~13 %
        # (bf16) faster at the paper's batch; the weights keep their layout. The transposed-conv decoder
        # stays NCHW: channels-last made its fp32 backward slower (benchmarks/results/throughput.md).
        images = images.reshape(-1, *images.shape[-3:]).contiguous(memory_format=torch.channels_last)
        return self.net(images).reshape(*lead, self.out_dim)  # flattened in (C, H, W) order, as before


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
        self.subpixel_forward = True  # CPU: the transposed convs' forward in sub-pixel form (see below)

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        """(..., F) -> (..., 3, 64, 64) mean images in the [-0.5, 0.5] scale."""
        lead = feature.shape[:-1]
        x = self.dense(feature.reshape(-1, feature.shape[-1]))  # (N, 32 * depth): a 1x1 "image"
        first = self.net[0]
        # The first transposed conv sees a 1x1 input, so it is exactly a dense layer to (C, 5, 5): one
        # product with the same weights, ~10x faster on CPU than oneDNN's transposed conv of a 1x1
        # input (forward + backward 3.2 s -> 0.3 s at the paper's batch; throughput.md).
        channels, kernel = first.out_channels, first.kernel_size
        bias = first.bias.repeat_interleave(kernel[0] * kernel[1])  # (C * k * k,), channel-major as the weight
        x = F.linear(x, first.weight.flatten(1).t(), bias).view(-1, channels, *kernel)
        for layer in self.net[1:]:
            if isinstance(layer, nn.ConvTranspose2d) and self.subpixel_forward and _subpixel_applies(x):
                x = conv_transpose_subpixel(x, layer)
            else:
                x = layer(x)
        return x.view(*lead, 3, 64, 64)

    def loss(self, feature: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """(B, T) negative log-likelihoods (up to a constant) of the (B, T, C, H, W) target images."""
        return 0.5 * ((self(feature) - target) ** 2).sum((-3, -2, -1))


def subpixel_weight(weight: torch.Tensor) -> tuple[torch.Tensor, int]:
    """A stride-2 transposed conv's (in, out, k, k) weight as a stride-1 conv's (4 out, in, s, s), s = ceil(k/2).

    Output pixel 2m + p of the transposed conv sums input m - j times tap 2j + p: per output parity a
    correlation with the flipped, parity-strided kernel (zero taps past k), which a pixel shuffle
    interleaves. Output channel order is (out, row parity, column parity), as ``pixel_shuffle`` reads it.
    """
    cin, cout, k, _ = weight.shape
    s = (k + 1) // 2
    padded = F.pad(weight, (0, 2 * s - k, 0, 2 * s - k))
    return padded.view(cin, cout, s, 2, s, 2).flip(2, 4).permute(1, 3, 5, 0, 2, 4).reshape(4 * cout, cin, s, s), s


def _subpixel_applies(x: torch.Tensor) -> bool:
    return x.device.type == "cpu" and not torch.compiler.is_compiling()


def conv_transpose_subpixel(x: torch.Tensor, layer: nn.ConvTranspose2d) -> torch.Tensor:
    """``layer(x)`` for a stride-2, unpadded transposed conv: forward as one stride-1 conv and a pixel
    shuffle, backward as the transposed conv's own (:class:`_SubpixelConvTranspose`); casts as CPU
    autocast would."""
    plain = layer.padding == (0, 0) and layer.output_padding == (0, 0) and layer.dilation == (1, 1)
    if layer.stride != (2, 2) or not plain or layer.groups != 1 or layer.bias is None:
        return layer(x)  # the sub-pixel form below is written for the decoder's layers only
    weight, bias = layer.weight, layer.bias
    dtype = autocast_dtype(x.device.type)
    if dtype is not None:
        x, weight, bias = x.to(dtype), weight.to(dtype), bias.to(dtype)
    with torch.autocast(x.device.type, enabled=False):
        return _SubpixelConvTranspose.apply(x, weight, bias)


class _SubpixelConvTranspose(torch.autograd.Function):
    """A stride-2 transposed conv whose forward runs as a stride-1 conv of the :func:`subpixel_weight`
    and a pixel shuffle, and whose gradients are the transposed conv's own, from the same kernels.

    On CPU oneDNN's transposed-conv forward is the slow direction: at the `small` preset's 768 frames
    the last decoder layer (24 -> 3 channels, 30 -> 64 pixels) takes 648 ms as a transposed conv and 249
    ms in this form (benchmarks/results/throughput.md); the sub-pixel conv's weight gradient is the slower
    one, so the backward stays native. Values equal the transposed conv's up to fp32 rounding order.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x, weight)
        sub, s = subpixel_weight(weight)
        k = weight.shape[-1]
        height, width = (x.shape[-2] - 1) * 2 + k, (x.shape[-1] - 1) * 2 + k
        out = F.conv2d(x, sub, bias.repeat_interleave(4), padding=s - 1)
        return F.pixel_shuffle(out, 2)[..., :height, :width].contiguous()

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        mask = [bool(need) for need in ctx.needs_input_grad]
        grads = torch.ops.aten.convolution_backward(
            grad.contiguous(), x, weight, [weight.shape[1]], [2, 2], [0, 0], [1, 1], True, [0, 0], 1, mask
        )
        return tuple(g if need else None for g, need in zip(grads, mask, strict=True))


def scale_images(frames: torch.Tensor) -> torch.Tensor:
    """uint8 frames -> DreamerV2's ``/255 - 0.5`` scale."""
    return frames.float() / 255.0 - 0.5


class ViTImageEncoder(nn.Module):
    """DreamerV2-ViT (appendix I): 8x8 pixel patches -> ViT (``ae_width`` x ``ae_depth``) -> mean-pooled (B, T, E)."""

    def __init__(self, config: MWMConfig):
        super().__init__()
        self.patch = _init_conv(nn.Conv2d(3, config.ae_width, config.patch_size, stride=config.patch_size))
        positions, _ = sincos_2d(config.ae_width, config.grid)
        self.tokens = FeatureEncoder(
            config,
            config.grid**2,
            in_dim=config.ae_width,
            width=config.ae_width,
            depth=config.ae_depth,
            heads=config.ae_heads,
            positions=positions,
        )
        self.out_dim = config.ae_width

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        lead = images.shape[:-3]
        patches = self.patch(images.reshape(-1, *images.shape[-3:])).flatten(2).transpose(1, 2)  # (B*T, P, D)
        return self.tokens(patches.view(*lead, *patches.shape[1:]))


class ViTImageDecoder(nn.Module):
    """DreamerV2-ViT: the RSSM feature token + 64 mask tokens -> ViT -> 8x8x3 pixel patches; Gaussian NLL."""

    def __init__(self, feature_size: int, config: MWMConfig):
        super().__init__()
        self.config = config
        positions, _ = sincos_2d(config.ae_decoder_width, config.grid)
        self.tokens = FeatureDecoder(
            feature_size,
            config,
            config.grid**2,
            width=config.ae_decoder_width,
            depth=config.ae_decoder_depth,
            heads=config.ae_decoder_heads,
            out_dim=config.patch_size**2 * 3,
            positions=positions,
        )

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        """(..., F) -> (..., 3, 64, 64) mean images in the [-0.5, 0.5] scale."""
        p, g = self.config.patch_size, self.config.grid
        patches = self.tokens(feature)  # (..., P, p*p*3), row-major patches with channels last
        lead = patches.shape[:-2]
        x = patches.reshape(-1, g, g, p, p, 3).permute(0, 5, 1, 3, 2, 4)
        return x.reshape(*lead, 3, g * p, g * p)

    def loss(self, feature: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """(B, T) negative log-likelihoods (up to a constant) of the (B, T, C, H, W) target images."""
        return 0.5 * ((self(feature) - target) ** 2).sum((-3, -2, -1))
