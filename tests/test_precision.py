"""bf16 / fp16 autocast and torch.compile compute the same losses as eager fp32 (within their precision)."""

import pytest
import torch

from sb3_mwm.dreamerv2.dreamerv2 import DREAMERV2_OVERRIDES
from sb3_mwm.dreamerv2.policies import DreamerV2Policy
from sb3_mwm.mwm.policies import MWMPolicy
from tests.helpers import ACTION_SPACE, OBS_SPACE, random_batch, tiny_config


def policy_losses_finite(metrics):
    return all(bool(torch.isfinite(value).all()) for key, value in metrics.items() if key.endswith("_loss"))


def _losses(policy_class, overrides, **options):
    torch.manual_seed(0)
    policy = policy_class(OBS_SPACE, ACTION_SPACE, config=tiny_config(**overrides, **options))
    batch = random_batch(batch=2, length=6)
    out = {}
    if hasattr(policy, "autoencoder"):
        torch.manual_seed(1)  # the same masks in every configuration
        out.update(policy.autoencoder_update(batch["observation"].flatten(0, 1), batch["reward"].flatten()))
    torch.manual_seed(2)  # the same latent samples
    post, metrics = policy.world_model_update(batch)
    out.update(metrics)
    torch.manual_seed(3)
    out.update(policy.behavior_update(post))
    return out


@pytest.mark.parametrize(
    "policy_class, overrides", [(MWMPolicy, {}), (DreamerV2Policy, DREAMERV2_OVERRIDES)], ids=["mwm", "dreamerv2"]
)
@pytest.mark.parametrize("amp", ["bf16", "fp16"])
def test_mixed_precision_matches_fp32(policy_class, overrides, amp):
    # fp16 is meant for CUDA (the algorithm refuses it elsewhere); the policy's path, GradScaler
    # included, runs the same on CPU, which is what this checks.
    fp32 = _losses(policy_class, overrides)
    bf16 = _losses(policy_class, overrides, amp=amp)
    for key in ("ae_loss", "model_loss", "reconstruction_loss", "reward_loss", "kl"):
        if key in fp32:
            # bf16 keeps 8 bits of mantissa: a few percent on a sum of thousands of terms.
            assert bf16[key].item() == pytest.approx(fp32[key].item(), rel=0.05, abs=1e-3), key
    if amp == "fp16":
        # The GradScaler's first steps start at scale 2**16 and may overflow and be skipped (that is its
        # job), so the world model the actor-critic imagines with differs from fp32's after one update.
        assert policy_losses_finite(bf16)
        return
    for key in ("critic_loss", "critic_value", "imagined_return"):
        # Imagination samples categorical latents for 10 steps: bf16 shifts their probabilities enough to
        # flip some samples, so the behaviour losses agree more loosely.
        assert bf16[key].item() == pytest.approx(fp32[key].item(), rel=0.2, abs=1e-2), key


def test_compiled_matches_eager():
    eager = _losses(MWMPolicy, {})
    compiled = _losses(MWMPolicy, {}, compile=True)
    for key in ("ae_loss", "model_loss", "kl", "actor_loss", "critic_loss"):
        assert compiled[key].item() == pytest.approx(eager[key].item(), rel=1e-3, abs=1e-5), key


def test_fp16_scales_the_losses_and_needs_cuda():
    policy = MWMPolicy(OBS_SPACE, ACTION_SPACE, config=tiny_config(amp="fp16"))
    batch = random_batch(batch=2, length=6)
    policy.world_model_update(batch)
    policy.check_finite()
    assert policy.model_optimizer.scaler is not None and policy.ae_optimizer.grad_scaling
    assert "scaler" in policy.model_optimizer.state_dict()
    if not torch.cuda.is_available():
        from sb3_mwm import MWM
        from tests.pointmass import PixelPointMass

        with pytest.raises(ValueError, match="amp='fp16' needs a CUDA device"):
            MWM(PixelPointMass(), preset="tiny", amp="fp16", device="cpu")


@pytest.mark.parametrize("tokens, width", [(66, 64), (17, 32)])
def test_cpu_bf16_attention_matches_fp32_attention_and_its_gradients(tokens, width):
    """Under CPU bf16 autocast, attention is two bf16 products and a softmax, not the fused kernel."""
    from sb3_mwm.common.layers import Attention

    torch.manual_seed(0)
    attention = Attention(width, 4)
    x = torch.randn(8, tokens, width, requires_grad=True)
    grad_out = torch.randn(8, tokens, width)
    reference = attention(x)
    reference.backward(grad_out)
    reference_grads = [x.grad.clone(), attention.qkv.weight.grad.clone()]
    x.grad = None
    attention.zero_grad()
    with torch.autocast("cpu", torch.bfloat16):
        out = attention(x)
    assert out.dtype == torch.bfloat16
    out.float().backward(grad_out)
    # bf16 rounds to 8 bits of mantissa (0.4 %) at every product: a few percent of each tensor's scale.
    assert (out.float() - reference).abs().max() < 0.03 * reference.abs().max()
    for grad, ref in zip([x.grad, attention.qkv.weight.grad], reference_grads):
        assert (grad - ref).abs().max() < 0.05 * ref.abs().max()
