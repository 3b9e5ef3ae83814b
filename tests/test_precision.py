"""bf16 / fp16 autocast and torch.compile compute the same losses as eager fp32 (within their precision)."""

import statistics

import numpy as np
import pytest
import torch

from sb3_mwm.dreamerv2.dreamerv2 import DREAMERV2_OVERRIDES
from sb3_mwm.dreamerv2.policies import DreamerV2Policy
from sb3_mwm.mwm.policies import MWMPolicy
from tests.helpers import ACTION_SPACE, OBS_SPACE, TEST_DEVICE, random_batch, tiny_config


def policy_losses_finite(metrics):
    return all(bool(torch.isfinite(value).all()) for key, value in metrics.items() if key.endswith("_loss"))


def _losses(policy_class, overrides, seed=0, **options):
    torch.manual_seed(seed)
    policy = policy_class(OBS_SPACE, ACTION_SPACE, config=tiny_config(**overrides, **options)).to(TEST_DEVICE)
    batch = random_batch(batch=2, length=6, device=TEST_DEVICE)
    out = {}
    if hasattr(policy, "autoencoder"):
        torch.manual_seed(seed + 1)  # the same masks in every configuration
        out.update(policy.autoencoder_update(batch["observation"].flatten(0, 1), batch["reward"].flatten()))
    torch.manual_seed(seed + 2)  # the same latent samples
    post, metrics = policy.world_model_update(batch)
    out.update(metrics)
    torch.manual_seed(seed + 3)
    out.update(policy.behavior_update(post))
    return out


# DreamerV2's heads start at Keras' Glorot scale (MWM's at 0.1), so from its first update its reward
# prediction follows the sampled latents that bf16 flips (0.44 against 0.48 at seed 0): not a precision
# error. Here its heads start at MWM's scale, so that the losses compare what the precisions compute.
PRECISION_CASES = [(MWMPolicy, {}), (DreamerV2Policy, {**DREAMERV2_OVERRIDES, "head_out_scale": 0.1})]


@pytest.mark.parametrize("policy_class, overrides", PRECISION_CASES, ids=["mwm", "dreamerv2"])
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
    # Imagination samples categorical latents for 10 steps: bf16 shifts their probabilities enough to
    # flip some samples, so one seed's behaviour losses can differ by their own size (the actor loss and
    # the imagined return are differences of rewards and values, near zero for some seeds). Over six
    # seeds the typical deviation is a few percent of the quantity's typical size (MWM <= 5 %).
    keys = ("actor_loss", "critic_loss", "critic_value", "imagined_reward", "imagined_return")
    deviations, sizes = {key: [] for key in keys}, {key: [] for key in keys}
    for seed in range(0, 60, 10):
        fp32 = _losses(policy_class, overrides, seed) if seed else fp32
        bf16 = _losses(policy_class, overrides, seed, amp=amp) if seed else bf16
        for key in keys:
            deviations[key].append(abs(bf16[key].item() - fp32[key].item()))
            sizes[key].append(abs(fp32[key].item()))
    for key in keys:
        assert statistics.median(deviations[key]) < 0.15 * statistics.mean(sizes[key]), (key, deviations[key])


def test_compiled_matches_eager():
    eager = _losses(MWMPolicy, {})
    compiled = _losses(MWMPolicy, {}, compile=True)
    for key in ("ae_loss", "model_loss", "kl", "actor_loss", "critic_loss"):
        assert compiled[key].item() == pytest.approx(eager[key].item(), rel=1e-3, abs=1e-5), key


def test_fp16_scales_the_losses_and_needs_cuda():
    policy = MWMPolicy(OBS_SPACE, ACTION_SPACE, config=tiny_config(amp="fp16")).to(TEST_DEVICE)
    batch = random_batch(batch=2, length=6, device=TEST_DEVICE)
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


def test_cpu_half_attention_backward_is_the_gradient_of_its_forward():
    """The hand-written attention backward against finite differences (in float64, the same code)."""
    from sb3_mwm.common.layers import _CPUHalfAttention

    torch.manual_seed(0)
    qkv = torch.randn(2, 5, 3 * 6, dtype=torch.float64, requires_grad=True)  # 2 heads of 3
    assert torch.autograd.gradcheck(lambda t: _CPUHalfAttention.apply(t, 2), (qkv,))
    # and it is attention: softmax(q k^T / sqrt(d)) v per head, heads merged
    q, k, v = qkv.detach().view(2, 5, 3, 2, 3).permute(2, 0, 3, 1, 4)
    expected = torch.nn.functional.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(2, 5, 6)
    torch.testing.assert_close(_CPUHalfAttention.apply(qkv.detach(), 2), expected)


def test_bias_fused_linear_matches_autograds_linear():
    """``linear`` (oneDNN with the bias in the product, bf16 on CPU): F.linear's values and gradients."""
    from sb3_mwm.common import layers

    if not layers._onednn_linear_works(torch.bfloat16):
        pytest.skip("oneDNN has no fused bf16 linear ops on this CPU or torch build")
    torch.manual_seed(0)
    leaves = [torch.randn(3, 40, 24), torch.randn(16, 24) * 0.2, torch.randn(16)]
    grad_out = torch.randn(3, 40, 16, dtype=torch.bfloat16)
    results = []
    for fused in (True, False):
        x, w, b = (t.bfloat16().requires_grad_() for t in leaves)
        layers.CPU_FUSED_TRAINING = fused
        try:
            y = layers.linear(x, w, b)
        finally:
            layers.CPU_FUSED_TRAINING = True
        assert (y.grad_fn.name() == "_BiasLinearBackward") == fused
        y.backward(grad_out)
        results.append([y.detach().float(), x.grad.float(), w.grad.float(), b.grad.float()])
    for fused, reference in zip(*results):  # bit for bit
        torch.testing.assert_close(fused, reference, rtol=0, atol=0)
    with torch.no_grad():  # without autograd: the plain oneDNN op
        assert layers.linear(*(t.bfloat16() for t in leaves)).grad_fn is None


@pytest.mark.parametrize("width", [64, 16, 32], ids=["head64", "head16", "head32"])
def test_fused_cpu_bf16_training_paths_match_autograds(width, monkeypatch):
    """Under CPU bf16 autocast the ViT trains through the fused attention and linear functions."""
    from sb3_mwm.common import layers

    if not layers._onednn_linear_works(torch.bfloat16):
        pytest.skip("oneDNN has no fused bf16 linear ops on this CPU or torch build")
    torch.manual_seed(0)
    vit = layers.ViT(4 * width, 2, 4)
    x = torch.randn(6, 17, 4 * width, requires_grad=True)
    weights = torch.randn(6, 17, 4 * width)
    calls = []
    attention = layers._CPUHalfAttention.apply
    monkeypatch.setattr(layers._CPUHalfAttention, "apply", lambda *a: calls.append(1) or attention(*a))

    def gradients(fused: bool, amp: bool = True):
        monkeypatch.setattr(layers, "CPU_FUSED_TRAINING", fused)
        vit.zero_grad()
        x.grad = None
        with torch.autocast("cpu", torch.bfloat16, enabled=amp):
            loss = (vit(x).float() * weights).mean()
        loss.backward()
        return [x.grad.clone()] + [p.grad.clone() for p in vit.parameters()]

    eager, fused = gradients(False), gradients(True)
    assert len(calls) == 2  # one per block, on the fused run only
    if width != 32:
        # 1/sqrt(d) a power of two (the paper's AE, the tiny preset): the same products and roundings
        # as autograd's path, bit for bit, although the scale is applied inside the products.
        for a, b in zip(eager, fused):
            torch.testing.assert_close(a, b, rtol=0, atol=0)
        return
    # d = 32: the fused path rounds the scaled scores and dq, dk once instead of twice; the rest of bf16's
    # rounding dominates, so its gradients are as close to fp32's as autograd's bf16 path (measured:
    # summed relative deviations 0.196 against 0.197, per tensor 0.87-1.13 times autograd's).
    exact = gradients(False, amp=False)
    deviation = {"eager": 0.0, "fused": 0.0}
    for a, b, ref in zip(eager, fused, exact):
        assert (b - ref).norm() <= 1.3 * (a - ref).norm() + 1e-12
        assert (b - a).abs().max() <= 0.05 * ref.abs().max()
        deviation["eager"] += ((a - ref).norm() / ref.norm()).item()
        deviation["fused"] += ((b - ref).norm() / ref.norm()).item()
    assert deviation["fused"] <= 1.05 * deviation["eager"]


@pytest.mark.parametrize("amp", [None, torch.bfloat16], ids=["fp32", "bf16"])
def test_fused_cpu_inference_vit_matches_the_eager_blocks(amp, monkeypatch):
    """Without gradients on CPU, the ViT runs on oneDNN's fused linear ops: same outputs, same dtype."""
    from sb3_mwm.common import layers
    from sb3_mwm.common.layers import ViT, _onednn_linear_works

    if not _onednn_linear_works(amp or torch.float32):
        pytest.skip("oneDNN has no fused bf16 linear ops on this CPU or torch build")
    torch.manual_seed(0)
    vit = ViT(64, 2, 4)
    x = torch.randn(6, 17, 64)
    calls = []
    fused_block = layers._fused_block
    monkeypatch.setattr(layers, "_fused_block", lambda *args: calls.append(1) or fused_block(*args))
    with torch.autocast("cpu", torch.bfloat16, enabled=amp is not None):
        vit(x)
        assert not calls  # gradients on: the eager blocks
        with torch.no_grad():
            fused = vit(x)
            assert len(calls) == 2  # one per block
            vit.fused_inference = False
            eager = vit(x)
    assert len(calls) == 2
    # Under bf16 autocast the residual stream, and so the output, is bf16 on both paths.
    assert fused.dtype == eager.dtype == (amp or torch.float32)
    # fp32: the same products in another summation order; bf16: GELU before rounding, not after.
    tolerance = 1e-5 if amp is None else 0.02
    assert (fused - eager).abs().max() < tolerance * eager.abs().max()


def test_channels_last_stem_input_computes_the_nchw_features():
    """The AE stem and DreamerV2's CNN take channels-last input; the tokens and embeddings are unchanged."""
    from sb3_mwm.dreamerv2.networks import ConvEncoder
    from sb3_mwm.mwm.autoencoder import MaskedAutoencoder

    torch.manual_seed(0)
    config = tiny_config()
    autoencoder = MaskedAutoencoder(config)
    frames = torch.randint(0, 256, (4, 3, 64, 64), dtype=torch.uint8)
    with torch.no_grad():
        nchw = autoencoder.stem(autoencoder.normalize(frames)).flatten(2).transpose(1, 2) + autoencoder.pos
        tokens = autoencoder.encoder(torch.cat([autoencoder.cls_token.expand(4, -1, -1), nchw], 1))
        torch.testing.assert_close(autoencoder.features(frames), tokens, rtol=1e-5, atol=1e-5)
        encoder = ConvEncoder(tiny_config(cnn_depth=4))
        images = torch.rand(2, 3, 3, 64, 64) - 0.5
        expected = encoder.net(images.flatten(0, 1)).flatten(1).view(2, 3, -1)
        torch.testing.assert_close(encoder(images), expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(
    "policy_class, overrides", [(MWMPolicy, {}), (DreamerV2Policy, DREAMERV2_OVERRIDES)], ids=["mwm", "dreamerv2"]
)
def test_bf16_keeps_bf16_states_and_forms_distributions_in_fp32(policy_class, overrides):
    """bf16 autocast: RSSM states and ViT streams in bf16 (the authors' mixed policy), heads and losses in fp32."""
    from sb3_mwm.common.rssm import flatten_state

    torch.manual_seed(0)
    policy = policy_class(OBS_SPACE, ACTION_SPACE, config=tiny_config(**overrides, amp="bf16"))
    batch = random_batch(batch=2, length=6)
    post, metrics = policy.world_model_update(batch)
    assert {value.dtype for value in post.values()} == {torch.bfloat16}
    assert all(value.dtype == torch.float32 for value in metrics.values())
    start = flatten_state(post)
    with policy.autocast():
        feature = policy.world_model.rssm.feature(start)
        assert feature.dtype == torch.bfloat16
        assert policy.world_model.reward(feature).dtype == torch.float32
        assert policy.actor_critic.critic(feature).dtype == torch.float32
        dist = policy.actor_critic.actor(feature)
        assert dist.loc.dtype == dist.scale.dtype == dist.rsample().dtype == torch.float32
        seq = policy.actor_critic.imagine(policy.world_model, start, 3)
        assert seq["feature"].dtype == torch.bfloat16 and seq["action"].dtype == torch.float32
    assert all(torch.isfinite(value).all() for value in policy.behavior_update(post).values())
    # Without autocast (and when acting, which runs in fp32), the states stay fp32.
    fp32 = policy_class(OBS_SPACE, ACTION_SPACE, config=tiny_config(**overrides))
    post, _ = fp32.world_model_update(batch)
    assert {value.dtype for value in post.values()} == {torch.float32}
    actions, _ = policy.predict(batch["observation"][:, 0].numpy())
    assert actions.dtype == np.float32 and np.isfinite(actions).all()


@pytest.fixture
def fresh_bf16_check():
    """native_bf16 re-evaluated under the test's patches (it is cached per process)."""
    from sb3_mwm.common import precision

    precision.native_bf16.cache_clear()
    yield precision
    precision.native_bf16.cache_clear()


@pytest.mark.parametrize(
    "flags, ratio, native",
    [
        (["amx_bf16", "avx512_bf16"], 0.2, True),  # AMX: bf16 several times faster
        (["avx512_bf16"], 0.6, True),
        (["amx_bf16"], 3.0, True),  # a busy machine stretching one ~50 us timing does not flip it
        (["avx512_bf16"], 40.0, False),  # flags claim it, the matmul says emulated
        ([], 0.2, False),  # AVX2 only: no timing needed
        (None, 40.0, False),  # flags unknown (not Linux): the timing decides
        (None, 0.5, True),
    ],
)
def test_auto_precision_follows_native_bf16_and_cannot_be_fooled(fresh_bf16_check, monkeypatch, flags, ratio, native):
    precision = fresh_bf16_check
    monkeypatch.setattr(precision, "cpu_bf16_flags", lambda: flags)
    monkeypatch.setattr(precision, "bf16_to_fp32_time_ratio", lambda: ratio)
    assert precision.native_bf16("cpu") is native
    assert precision.resolve_amp("auto", "cpu") == ("bf16" if native else "none")
    policy = MWMPolicy(OBS_SPACE, ACTION_SPACE, config=tiny_config(amp="auto"))
    assert policy.amp == ("bf16" if native else "none")
    assert policy.config.amp == "auto"  # a saved model resolves again on the machine that loads it
    assert precision.resolve_amp("none", "cpu") == "none"


def test_a_probe_stretched_once_by_a_busy_machine_does_not_pick_fp32(fresh_bf16_check, monkeypatch):
    precision = fresh_bf16_check
    monkeypatch.setattr(precision, "cpu_bf16_flags", lambda: ["avx512_bf16"])
    ratios = iter([36.0, 0.5])  # one timing preempted, then the real one
    monkeypatch.setattr(precision, "bf16_to_fp32_time_ratio", lambda: next(ratios))
    assert precision.native_bf16("cpu") is True
    precision.native_bf16.cache_clear()
    calls = []
    monkeypatch.setattr(precision, "bf16_to_fp32_time_ratio", lambda: calls.append(1) or 40.0)
    assert precision.native_bf16("cpu") is False and len(calls) == precision.PROBE_TRIES  # emulated every time


def test_the_bf16_probe_times_one_core_and_restores_the_threads(monkeypatch):
    from sb3_mwm.common import precision

    threads = torch.get_num_threads()
    seen = []
    monkeypatch.setattr(precision, "_matmul_seconds", lambda *args: seen.append(torch.get_num_threads()) or 1.0)
    torch.set_num_threads(2)
    try:
        assert precision.bf16_to_fp32_time_ratio() == 1.0
        assert seen == [1, 1] and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(threads)


def test_explicit_bf16_on_an_emulating_cpu_warns_with_the_slowdown(fresh_bf16_check, monkeypatch):
    precision = fresh_bf16_check
    monkeypatch.setattr(precision, "cpu_bf16_flags", lambda: [])
    with pytest.warns(UserWarning, match=r"without native bf16.*~40x slower"):
        assert precision.resolve_amp("bf16", "cpu") == "bf16"
    with pytest.raises(ValueError, match="amp must be one of"):
        precision.resolve_amp("bfloat16", "cpu")


def test_the_real_probe_agrees_with_the_flags_of_this_cpu(fresh_bf16_check):
    precision = fresh_bf16_check
    flags = precision.cpu_bf16_flags()
    if flags is None:
        pytest.skip("the CPU's flags are not readable here")
    for _ in range(3):  # every time, not once by luck
        precision.native_bf16.cache_clear()
        assert precision.native_bf16("cpu") is bool(flags), flags


def test_bf16_timing_probe_is_small_and_positive():
    from sb3_mwm.common.precision import bf16_to_fp32_time_ratio, cpu_model

    assert bf16_to_fp32_time_ratio(size=32, repeats=1) > 0
    assert isinstance(cpu_model(), str) and cpu_model()


def test_cpu_model_names_the_core_behind_a_generic_name(monkeypatch):
    """A VM's "AMD EPYC" covers Zen 1 to Zen 4: the family / model / stepping say which one a timing ran on."""
    from sb3_mwm.common import precision

    fields = {"model name": "AMD EPYC", "cpu family": "25", "model": "1", "stepping": "1"}
    monkeypatch.setattr(precision, "_cpuinfo", fields.get)
    assert precision.cpu_model() == "AMD EPYC (family 25 model 1 stepping 1)"
    del fields["stepping"]  # a CPU (or /proc/cpuinfo) without the numbers keeps its bare name
    assert precision.cpu_model() == "AMD EPYC"


def test_cpuinfo_matches_whole_field_names(monkeypatch, tmp_path):
    """``model`` is not ``model name``: each lookup reads only its own field."""
    from sb3_mwm.common import precision

    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\ncpu family\t: 23\nmodel\t\t: 1\nmodel name\t: AMD EPYC\nstepping\t: 2\n")
    monkeypatch.setattr(precision, "CPUINFO", str(info))
    assert (precision._cpuinfo("model"), precision._cpuinfo("model name"), precision._cpuinfo("flags")) == (
        "1",
        "AMD EPYC",
        None,
    )
    assert precision.cpu_model() == "AMD EPYC (family 23 model 1 stepping 2)"


def test_the_bf16_probe_leaves_the_global_rng_alone(fresh_bf16_check):
    """The probe runs lazily, at a model's first autocast: drawing from the global RNG there shifted every
    later draw of a seeded run by whether the probe had run before in the process."""
    precision = fresh_bf16_check
    torch.manual_seed(0)
    expected = torch.rand(3)
    torch.manual_seed(0)
    precision.native_bf16("cpu")  # not cached: the timed probe runs where the flags claim bf16
    precision.bf16_to_fp32_time_ratio(size=16, repeats=1)
    assert torch.equal(torch.rand(3), expected)
