"""The DreamerV2 baseline's own parts: CNN encoder/decoder, pixel gradients, gradient isolation."""

import pytest
import torch
from torch import nn

from sb3_mwm.common.config import get_config
from sb3_mwm.common.utils import parameter_counts
from sb3_mwm.dreamerv2.dreamerv2 import DREAMERV2_OVERRIDES
from sb3_mwm.dreamerv2.networks import ConvDecoder, ConvEncoder, conv_transpose_subpixel, scale_images
from sb3_mwm.dreamerv2.policies import DreamerV2Policy
from tests.helpers import ACTION_SPACE, OBS_SPACE, random_batch, tiny_config


def tiny_dreamer():
    return DreamerV2Policy(OBS_SPACE, ACTION_SPACE, config=tiny_config(**DREAMERV2_OVERRIDES))


def _grads(module):
    return [p.grad for p in module.parameters() if p.grad is not None and p.grad.abs().sum() > 0]


def test_cnn_shapes_and_image_scale():
    config = get_config("tiny")
    encoder, decoder = ConvEncoder(config), ConvDecoder(config.feature_size, config)
    frames = torch.randint(0, 256, (2, 3, 3, 64, 64), dtype=torch.uint8)
    images = scale_images(frames)
    assert images.min() >= -0.5 and images.max() <= 0.5
    assert encoder(images).shape == (2, 3, encoder.out_dim) and encoder.out_dim == 32 * config.cnn_depth
    feature = torch.randn(2, 3, config.feature_size)
    assert decoder(feature).shape == (2, 3, 3, 64, 64) and decoder.loss(feature, images).shape == (2, 3)


def test_decoder_first_layer_as_a_product_is_the_transposed_conv():
    """The first transposed conv (of a 1x1 input) runs as one product: same outputs and gradients."""
    torch.manual_seed(0)
    config = get_config("tiny")
    decoder = ConvDecoder(config.feature_size, config)
    feature = torch.randn(5, config.feature_size, requires_grad=True)
    first = decoder.net[0]
    images = decoder(feature).view(5, 3, 64, 64)
    reference = decoder.net(decoder.dense(feature).view(5, -1, 1, 1))  # nn.ConvTranspose2d itself
    torch.testing.assert_close(images, reference, rtol=1e-5, atol=1e-6)
    grad = torch.randn_like(reference)
    inputs = [feature, first.weight, first.bias]
    for got, want in zip(torch.autograd.grad(images, inputs, grad), torch.autograd.grad(reference, inputs, grad)):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("cin, cout, kernel, size", [(12, 6, 5, 5), (6, 4, 6, 13), (4, 3, 6, 30), (3, 5, 3, 7)])
def test_subpixel_forward_is_the_transposed_conv(cin, cout, kernel, size):
    """The decoder's transposed convs computed forward as a stride-1 conv + pixel shuffle: the same
    outputs (up to rounding order) and the transposed conv's own gradients."""
    torch.manual_seed(0)
    layer = nn.ConvTranspose2d(cin, cout, kernel, stride=2)
    x = torch.randn(3, cin, size, size, requires_grad=True)
    got, want = conv_transpose_subpixel(x, layer), layer(x)
    assert got.shape == want.shape and got.is_contiguous()
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    grad = torch.randn_like(want)
    inputs = [x, layer.weight, layer.bias]
    for a, b in zip(torch.autograd.grad(got, inputs, grad), torch.autograd.grad(want, inputs, grad), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    only_x = torch.autograd.grad(conv_transpose_subpixel(x, layer).sum(), x)[0]  # a partial mask
    torch.testing.assert_close(only_x, torch.autograd.grad(layer(x).sum(), x)[0])
    for other in (nn.ConvTranspose2d(cin, cout, kernel, stride=2, bias=False), nn.ConvTranspose2d(cin, cout, 3)):
        torch.testing.assert_close(conv_transpose_subpixel(x, other), other(x))  # falls back to the layer


def test_decoder_with_and_without_the_subpixel_forward():
    """The whole decoder, fp32 and under CPU bf16 autocast: outputs, loss gradients of every parameter."""
    torch.manual_seed(0)
    config = get_config("tiny")
    decoder = ConvDecoder(config.feature_size, config)
    feature, target = torch.randn(4, config.feature_size), torch.rand(4, 3, 64, 64) - 0.5
    for dtype, tolerance in ((None, 1e-5), (torch.bfloat16, 2e-2)):
        results = []
        for subpixel in (True, False):
            decoder.subpixel_forward = subpixel
            decoder.zero_grad()
            with torch.autocast("cpu", dtype=dtype or torch.bfloat16, enabled=dtype is not None):
                images = decoder(feature)
                loss = decoder.loss(feature, target).mean()
            loss.backward()
            results.append((images.float(), [p.grad.clone() for p in decoder.parameters()]))
        (images, grads), (reference, reference_grads) = results
        scale = reference.abs().max()
        assert (images - reference).abs().max() <= tolerance * scale
        for got, want in zip(grads, reference_grads, strict=True):
            assert (got - want).abs().max() <= tolerance * max(want.abs().max(), 1e-6)


def test_paper_size_matches_the_paper():
    policy = DreamerV2Policy(OBS_SPACE, ACTION_SPACE, config=get_config("metaworld", **DREAMERV2_OVERRIDES))
    counts = parameter_counts(policy)
    assert abs(counts["total"] - 33.2e6) < 0.3e6  # the MWM paper's DreamerV2: 33.2 M
    assert "autoencoder" not in counts


def test_pixels_train_the_whole_world_model_and_nothing_else():
    torch.manual_seed(0)
    policy = tiny_dreamer()
    batch = random_batch()
    inputs, target = policy.model_inputs(batch["observation"])
    loss, post, _ = policy.world_model.loss(
        inputs, target, batch["action"], batch["reward"], batch["is_first"], batch["is_terminal"]
    )
    loss.backward()
    # The decoder is a grad head: the encoder learns from the pixel reconstruction.
    assert _grads(policy.world_model.encoder) and _grads(policy.world_model.rssm) and _grads(policy.world_model.decoder)
    assert not _grads(policy.actor_critic)
    policy.zero_grad(set_to_none=True)
    start = {k: v.detach().flatten(0, 1) for k, v in post.items()}
    actor_loss, critic_loss, _ = policy.actor_critic.losses(policy.world_model, start)
    actor_loss.backward(retain_graph=True)
    assert (
        _grads(policy.actor_critic.actor) and not _grads(policy.world_model) and not _grads(policy.actor_critic.critic)
    )
    policy.zero_grad(set_to_none=True)
    critic_loss.backward()
    assert _grads(policy.actor_critic.critic) and not _grads(policy.actor_critic.actor)


def test_world_model_fits_a_fixed_batch():
    torch.manual_seed(0)
    policy = tiny_dreamer()
    batch = random_batch(batch=2, length=6)
    batch["observation"] = torch.zeros_like(batch["observation"])
    batch["observation"][:, :, 1, 16:48, 16:48] = 200
    first = policy.world_model_update(batch)[1]["reconstruction_loss"].item()
    for _ in range(60):
        last = policy.world_model_update(batch)[1]["reconstruction_loss"].item()
    assert last < 0.5 * first
