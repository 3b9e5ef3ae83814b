"""MWM's modules, losses and optimisers in isolation (tiny preset unless said)."""

import numpy as np
import pytest
import torch

from sb3_mwm.common.behavior import Actor, lambda_return
from sb3_mwm.common.config import PRESETS, MWMConfig, get_config
from sb3_mwm.common.distributions import TruncatedNormal, categorical_kl, symexp, symlog
from sb3_mwm.common.layers import count_parameters, sincos_2d
from sb3_mwm.common.optim import ModuleOptimizer, NonFiniteLossError, raise_if_not_finite
from sb3_mwm.common.rssm import RSSM
from sb3_mwm.common.token_vit import FeatureDecoder, FeatureEncoder
from sb3_mwm.mwm.autoencoder import MaskedAutoencoder
from sb3_mwm.mwm.policies import MWMPolicy
from tests.helpers import ACTION_SPACE, OBS_SPACE, random_batch, tiny_config


def test_presets_differ_exactly_as_the_paper_says():
    base = get_config("metaworld")
    assert base == MWMConfig()  # the defaults are the paper's Meta-World values
    assert (base.batch_size, base.batch_length, base.ae_batch_size) == (50, 50, 1024)
    assert (base.kl_scale, base.free_bits, base.reward_norm_momentum, base.discount_head) == (
        1.0,
        0.01,
        0.99,
        False,
    )
    dmc, rlbench = get_config("dmc"), get_config("rlbench")
    assert dmc.batch_size == 16 and dmc.reward_norm_momentum is None and not dmc.prioritize_ends
    assert (rlbench.kl_scale, rlbench.free_bits, rlbench.discount_head) == (0.1, 0.1, True)
    assert set(PRESETS) == {"metaworld", "dmc", "rlbench", "small", "tiny"}
    with pytest.raises(TypeError, match="Unknown MWM option"):
        get_config("tiny", batch_sise=3)
    with pytest.raises(ValueError, match="Unknown preset"):
        get_config("huge")


def test_small_preset_keeps_the_papers_structure_and_schedule():
    small, paper = get_config("small"), get_config("metaworld")
    sizes = {"stem_channels", "ae_width", "ae_depth", "ae_decoder_width", "ae_decoder_depth", "ae_batch_size"}
    sizes |= {"ae_init_updates", "ae_warmup", "wm_width", "wm_depth", "wm_decoder_depth", "deter", "hidden"}
    sizes |= {"stoch", "classes", "units", "mlp_layers", "batch_size", "batch_length", "buffer_size", "cnn_depth"}
    changed = {f for f in sizes | {"amp", "preset"} if getattr(small, f) != getattr(paper, f)}
    assert changed == sizes | {"amp", "preset"}  # every size differs on purpose; nothing else does
    for name in MWMConfig.__dataclass_fields__:
        if name not in changed:
            assert getattr(small, name) == getattr(paper, name), name  # masking, horizon, lrs, schedule
    assert small.amp == "auto" and small.mask_ratio == 0.75 and small.horizon == 15 and small.train_every == 5
    policy = MWMPolicy(OBS_SPACE, ACTION_SPACE, config=small)
    assert 2e6 < count_parameters(policy) < 5e6


def test_paper_size_parameter_count():
    policy = MWMPolicy(OBS_SPACE, ACTION_SPACE, config=get_config("metaworld"))
    total = count_parameters(policy)
    without_target = total - count_parameters(policy.actor_critic.target_critic)
    assert 23e6 <= total <= 27.5e6
    assert abs(without_target - 24.2e6) < 0.2e6  # the rebuild of the authors' model


def test_autoencoder_shapes_and_masking_counts():
    config = tiny_config()
    ae = MaskedAutoencoder(config)
    frames = torch.randint(0, 256, (6, 3, 64, 64), dtype=torch.uint8)
    tokens, ids_keep = ae.encode(frames, 0.75)
    assert tokens.shape == (6, 1 + 16, config.ae_width) and ids_keep.shape == (6, 16)
    # Exactly 16 distinct tokens kept per frame, masks independent across frames.
    assert all(len(set(row.tolist())) == 16 for row in ids_keep)
    assert len({tuple(sorted(row.tolist())) for row in ids_keep}) > 1
    _, mask = ae.random_mask(1000, "cpu", 0.75)
    assert (mask.sum(1) == 48).all()
    pixels, reward = ae.decode(tokens, ids_keep)
    assert pixels.shape == (6, 64, 8 * 8 * 3) and reward.shape == (6,)
    features = ae.features(frames)
    assert features.shape == (6, 65, config.ae_width) and not features.requires_grad
    images = ae.reconstruct(frames)
    assert images["reconstruction"].shape == (6, 3, 64, 64) and images["mask"].shape == (6, 1, 64, 64)
    assert images["mask"].mean(dim=(1, 2, 3)).allclose(torch.full((6,), 0.25))
    assert ae.unpatchify(ae.patchify(frames.float())).equal(frames.float())


def test_paper_size_feature_shape():
    ae = MaskedAutoencoder(get_config("metaworld"))
    assert ae.features(torch.zeros(2, 3, 64, 64, dtype=torch.uint8)).shape == (2, 65, 256)


def test_sincos_positions():
    patches, corner = sincos_2d(32, 8)
    assert patches.shape == (64, 32) and corner.shape == (32,)
    assert not any(torch.allclose(corner, p) for p in patches)  # the corner is a position of its own
    assert patches.abs().max() <= 1.0


def test_feature_decoder_input_is_the_feature_token_then_positioned_mask_tokens():
    """The decoder's ViT input: [feature_in(f) + pos_0, mask_token + pos_1..N] (appendix E.2), gradients included."""
    torch.manual_seed(0)
    config = tiny_config()
    decoder = FeatureDecoder(config.feature_size, config)
    seen = {}
    decoder.vit.register_forward_hook(lambda module, args, out: seen.update(x=args[0]))
    feature = torch.randn(3, 2, config.feature_size)
    decoder(feature).square().sum().backward()
    grad = decoder.mask_token.grad.clone()
    x = decoder.feature_in(feature.reshape(6, -1))[:, None]
    expected = torch.cat([x, decoder.mask_token.expand(6, decoder.tokens, -1)], 1) + decoder.pos
    torch.testing.assert_close(seen["x"], expected, rtol=0, atol=0)
    decoder.zero_grad()
    decoder.out(decoder.vit(expected)[:, 1:]).square().sum().backward()
    torch.testing.assert_close(grad, decoder.mask_token.grad)


def test_world_model_modules_shapes():
    config = tiny_config()
    encoder = FeatureEncoder(config)
    tokens = torch.randn(2, 5, 65, config.ae_width)
    assert encoder(tokens).shape == (2, 5, config.wm_width)
    decoder = FeatureDecoder(config.feature_size, config)
    feature = torch.randn(2, 5, config.feature_size)
    assert decoder(feature).shape == (2, 5, 65, config.ae_width)
    assert decoder.loss(feature, tokens).shape == (2, 5)
    rssm = RSSM(config.wm_width, 4, config.deter, config.hidden, config.stoch, config.classes)
    embed, action = torch.randn(2, 5, config.wm_width), torch.randn(2, 5, 4)
    is_first = torch.zeros(2, 5)
    post, prior = rssm.observe(embed, action, is_first)
    assert post["deter"].shape == (2, 5, config.deter) and post["stoch"].shape == (
        2,
        5,
        config.stoch * config.classes,
    )
    assert post["logits"].shape == (2, 5, config.stoch, config.classes)
    # Straight-through one-hot samples: exactly one class per variable.
    assert (
        post["stoch"].detach().view(2, 5, config.stoch, config.classes).sum(-1).allclose(torch.ones(2, 5, config.stoch))
    )
    start = {k: v[:, -1] for k, v in post.items()}
    assert rssm.imagine(torch.randn(2, 7, 4), start)["deter"].shape == (2, 7, config.deter)
    assert rssm.feature(post).shape == (2, 5, config.feature_size)


def test_is_first_resets_the_state():
    config = tiny_config()
    rssm = RSSM(config.wm_width, 4, config.deter, config.hidden, config.stoch, config.classes)
    embed, action = torch.randn(1, 1, config.wm_width), torch.randn(1, 1, 4)
    state = {k: torch.randn_like(v) for k, v in rssm.initial(1, "cpu").items()}
    torch.manual_seed(0)
    reset, _ = rssm.observe(embed, action, torch.ones(1, 1), state)
    torch.manual_seed(0)
    fresh, _ = rssm.observe(embed, torch.zeros(1, 1, 4), torch.ones(1, 1))
    assert torch.allclose(reset["deter"], fresh["deter"])


def _rssm_gradients(rssm: RSSM, deferred: bool, amp: bool) -> tuple[dict, torch.Tensor, torch.Tensor]:
    torch.manual_seed(1)
    embed = torch.randn(6, 9, 24, requires_grad=True)
    action, is_first = torch.randn(6, 9, 4), torch.zeros(6, 9)
    is_first[:, 0], is_first[2, 4] = 1, 1
    rssm.deferred_weight_grads = deferred
    rssm.zero_grad()
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=amp):
        post, prior = rssm.observe(embed, action, is_first)
        imagined = rssm.imagine(torch.randn(6, 3, 4), {k: v[:, -1] for k, v in post.items()})
        loss = (rssm.feature(post).float() ** 2).mean() + prior["logits"].float().logsumexp(-1).mean()
        loss = loss + (rssm.feature(imagined).float() ** 2).mean()
    loss.backward()
    return {n: p.grad.clone() for n, p in rssm.named_parameters()}, embed.grad, loss.detach()


def test_rssm_deferred_weight_gradients_equal_per_step_gradients():
    """One weight-gradient product per loop gives autograd's per-step sum (fp32: to rounding)."""
    torch.manual_seed(0)
    rssm = RSSM(24, 4, deter=32, hidden=16, stoch=4, classes=5, img_in_activation=True)
    reference, embed_grad, loss = _rssm_gradients(rssm, deferred=False, amp=False)
    deferred, deferred_embed_grad, deferred_loss = _rssm_gradients(rssm, deferred=True, amp=False)
    assert torch.equal(loss, deferred_loss) and torch.equal(embed_grad, deferred_embed_grad)
    for name, grad in reference.items():
        assert grad.abs().sum() > 0, name
        torch.testing.assert_close(deferred[name], grad, rtol=1e-5, atol=1e-7, msg=name)
    # bf16 autocast: the same forward (losses equal); the weight gradients differ by bf16 rounding only,
    # since the deferred sum over steps is accumulated inside one GEMM instead of step by step in bf16.
    bf16, _, bf16_loss = _rssm_gradients(rssm, deferred=False, amp=True)
    bf16_deferred, _, bf16_deferred_loss = _rssm_gradients(rssm, deferred=True, amp=True)
    assert torch.equal(bf16_loss, bf16_deferred_loss)
    for name, grad in bf16.items():
        assert ((bf16_deferred[name] - grad).norm() / grad.norm()).item() < 0.02, name


def test_stepwise_linear_sums_steps_frees_its_pairs_and_survives_retain_graph():
    from sb3_mwm.common.deferred import StepwiseLinear

    torch.manual_seed(0)
    layer = torch.nn.Linear(5, 3)
    xs = [torch.randn(4, 5, requires_grad=True) for _ in range(6)]
    loss = sum((torch.tanh(layer(x)) ** 2).sum() for x in xs)
    expected = torch.autograd.grad(loss, [layer.weight, layer.bias, *xs])
    stepwise = StepwiseLinear(layer, "cpu")
    loss = sum((torch.tanh(stepwise(x)) ** 2).sum() for x in xs)
    loss.backward(retain_graph=True)
    got = [layer.weight.grad.clone(), layer.bias.grad.clone(), *(x.grad.clone() for x in xs)]
    for g, e in zip(got, expected):
        torch.testing.assert_close(g, e)
    assert not stepwise.pairs.inputs and not stepwise.pairs.grads  # nothing kept after the backward
    loss.backward()  # a second pass over the retained graph accumulates the same gradients again
    torch.testing.assert_close(layer.weight.grad, 2 * expected[0])
    torch.testing.assert_close(layer.bias.grad, 2 * expected[1])


def test_rssm_loop_layers_keep_no_graph_when_frozen_or_without_grad():
    rssm = RSSM(24, 4, deter=32, hidden=16, stoch=4, classes=5)
    with torch.no_grad():
        assert all(layer.token is None for layer in rssm.loop_layers("cpu").values())
    rssm.requires_grad_(False)
    layers = rssm.loop_layers("cpu")
    assert all(layer.token is None for layer in layers.values())
    state = rssm.initial(3, "cpu")
    action = torch.randn(3, 4, requires_grad=True)
    # Frozen weights: activations still carry gradients (the actor's dynamics backprop).
    rssm.img_step(state, action, layers=layers)["deter"].sum().backward()
    assert action.grad is not None and action.grad.abs().sum() > 0
    assert all(p.grad is None for p in rssm.parameters())
    rssm.deferred_weight_grads = False
    assert rssm.loop_layers("cpu")["gru"] is rssm.gru.layer


def test_lambda_return_hand_computed():
    reward = torch.tensor([1.0, 2.0, 3.0])
    value = torch.tensor([10.0, 20.0, 30.0])
    discount = torch.full((3,), 0.9)
    bootstrap, lam = torch.tensor(40.0), 0.5
    # Backwards: V_2 = r_2 + g * v_H (the last step bootstraps from the critic), then
    # V_t = r_t + g * ((1 - lam) * v_{t+1} + lam * V_{t+1}).
    v2 = 3.0 + 0.9 * 40.0  # 39.0
    v1 = 2.0 + 0.9 * (0.5 * 30.0 + 0.5 * v2)  # 33.05
    v0 = 1.0 + 0.9 * (0.5 * 20.0 + 0.5 * v1)  # 24.8725
    result = lambda_return(reward, value, discount, bootstrap, lam)
    assert torch.allclose(result, torch.tensor([v0, v1, v2]))
    # lambda = 0 is one-step TD, lambda = 1 the discounted Monte-Carlo return with bootstrap.
    assert torch.allclose(
        lambda_return(reward, value, discount, bootstrap, 0.0),
        reward + 0.9 * torch.tensor([20.0, 30.0, 40.0]),
    )
    mc0 = 1 + 0.9 * 2 + 0.81 * 3 + 0.729 * 40
    assert torch.isclose(lambda_return(reward, value, discount, bootstrap, 1.0)[0], torch.tensor(mc0))


def test_kl_balancing_splits_gradients_and_free_bits_clip():
    config = tiny_config()
    rssm = RSSM(8, 2, 16, 16, config.stoch, config.classes)
    post_logits = torch.randn(4, 3, config.stoch, config.classes, requires_grad=True)
    prior_logits = torch.randn(4, 3, config.stoch, config.classes, requires_grad=True)
    loss, value = rssm.kl_loss({"logits": post_logits}, {"logits": prior_logits}, 0.8, 1.0, 0.0, True)
    loss.backward()
    plain_post = post_logits.detach().clone().requires_grad_(True)
    plain_prior = prior_logits.detach().clone().requires_grad_(True)
    categorical_kl(plain_post, plain_prior).mean().backward()
    assert torch.allclose(prior_logits.grad, 0.8 * plain_prior.grad, atol=1e-6)
    assert torch.allclose(post_logits.grad, 0.2 * plain_post.grad, atol=1e-6)
    assert torch.isclose(value, categorical_kl(post_logits, prior_logits).mean())
    # Free bits per element: values below the threshold are clipped individually (no gradient).
    same = torch.zeros(2, 1, config.stoch, config.classes, requires_grad=True)
    clipped, _ = rssm.kl_loss({"logits": same}, {"logits": same.detach().clone()}, 0.8, 1.0, 0.5, True)
    assert clipped.item() == pytest.approx(0.5)
    kl_values = torch.tensor([0.0, 2.0])
    logits_q = torch.zeros(2, 1, 1, 2)
    # Build posteriors whose KL to a uniform prior is ~0 and ~large, then compare the two modes.
    logits_p = torch.stack([torch.zeros(1, 1, 2), torch.tensor([[[8.0, -8.0]]])])
    per_element, _ = rssm.kl_loss({"logits": logits_p}, {"logits": logits_q}, 0.8, 1.0, 0.3, True)
    on_mean, _ = rssm.kl_loss({"logits": logits_p}, {"logits": logits_q}, 0.8, 1.0, 0.3, False)
    kl = categorical_kl(logits_p, logits_q).squeeze(1)
    assert kl_values.shape == kl.shape
    assert per_element.item() == pytest.approx(((kl.clamp(min=0.3)).mean()).item(), rel=1e-5)
    assert on_mean.item() == pytest.approx(max(kl.mean().item(), 0.3), rel=1e-5)
    # Per element, a (b, t) KL above 100 counts as 100 and sends no gradient (the authors clip both ways).
    far_post = torch.tensor([[[[50.0, -50.0]]], [[[0.0, 0.0]]]], requires_grad=True)  # (2, 1, 1, 2)
    far_prior = torch.tensor([[[[-100.0, 100.0]]], [[[0.0, 0.0]]]], requires_grad=True)
    huge, _ = rssm.kl_loss({"logits": far_post}, {"logits": far_prior}, 0.8, 1.0, 0.0, True)
    assert categorical_kl(far_post, far_prior)[0, 0].item() > 150
    assert huge.item() == pytest.approx(100.0 / 2, rel=1e-5)
    huge.backward()
    assert far_post.grad[0].abs().max() == 0 and far_prior.grad[0].abs().max() == 0
    on_mean_huge, _ = rssm.kl_loss({"logits": far_post}, {"logits": far_prior}, 0.8, 1.0, 0.0, False)
    assert on_mean_huge.item() > 75  # DreamerV2's clip of the mean has no upper bound


def test_symlog_symexp_invert():
    x = torch.tensor([-1e4, -3.0, -0.5, 0.0, 0.5, 3.0, 1e4], dtype=torch.float64)
    assert torch.allclose(symexp(symlog(x)), x)
    assert torch.allclose(symlog(x), torch.sign(x) * torch.log1p(x.abs()))


def test_actor_samples_in_bounds_with_finite_entropy():
    config = tiny_config()
    actor = Actor(config.feature_size, 4, config)
    policy = actor(torch.randn(512, config.feature_size) * 10)
    samples = policy.rsample()
    assert samples.min() >= -1 and samples.max() <= 1
    assert torch.isfinite(policy.entropy()).all() and torch.isfinite(policy.log_prob(samples)).all()
    assert ((policy.scale >= 0.1 - 1e-6) & (policy.scale <= 1.0 + 1e-6)).all()
    # The truncated normal's entropy matches a numerical integral of its density.
    dist = TruncatedNormal(torch.tensor([[0.3]]), torch.tensor([[0.5]]))
    grid = torch.linspace(-1, 1, 20001)[:, None, None]
    log_p = dist.log_prob(grid.expand(-1, 1, 1))
    numerical = -(log_p.exp() * log_p).sum() * (2 / 20000)
    assert dist.entropy().item() == pytest.approx(numerical.item(), abs=1e-3)
    assert (log_p.exp().sum() * (2 / 20000)).item() == pytest.approx(1.0, abs=1e-3)


def _grads(module):
    return [p.grad for p in module.parameters() if p.grad is not None and p.grad.abs().sum() > 0]


def test_gradient_isolation_between_the_four_optimisers():
    torch.manual_seed(0)
    policy = MWMPolicy(OBS_SPACE, ACTION_SPACE, config=tiny_config())
    ac = policy.actor_critic
    batch = random_batch()
    # The AE loss touches only the AE.
    loss, _ = policy.autoencoder.loss(batch["observation"].flatten(0, 1), batch["reward"].flatten())
    loss.backward()
    assert _grads(policy.autoencoder)
    assert not _grads(policy.world_model) and not _grads(ac)
    policy.zero_grad(set_to_none=True)
    # The world-model loss reads detached AE features: the AE and the actor-critic stay untouched.
    inputs, target = policy.model_inputs(batch["observation"])
    loss, post, _ = policy.world_model.loss(
        inputs, target, batch["action"], batch["reward"], batch["is_first"], batch["is_terminal"]
    )
    loss.backward()
    assert _grads(policy.world_model) and not _grads(policy.autoencoder) and not _grads(ac)
    policy.zero_grad(set_to_none=True)
    # The actor loss updates only the actor; the critic loss only the critic.
    start = {k: v.detach().flatten(0, 1) for k, v in post.items()}
    actor_loss, critic_loss, _ = ac.losses(policy.world_model, start)
    actor_loss.backward(retain_graph=True)
    assert _grads(ac.actor) and not _grads(ac.critic) and not _grads(policy.world_model)
    assert not _grads(policy.autoencoder) and not _grads(ac.target_critic)
    policy.zero_grad(set_to_none=True)
    critic_loss.backward()
    assert _grads(ac.critic) and not _grads(ac.actor) and not _grads(policy.world_model)
    # A full actor step leaves the world model and the critic parameters unchanged.
    before_wm = [p.clone() for p in policy.world_model.parameters()]
    before_critic = [p.clone() for p in ac.critic.parameters()]
    before_actor = [p.clone() for p in ac.actor.parameters()]
    actor_loss, _, _ = ac.losses(policy.world_model, start)
    policy.actor_optimizer.step(actor_loss)
    assert all(torch.equal(a, b) for a, b in zip(before_wm, policy.world_model.parameters()))
    assert all(torch.equal(a, b) for a, b in zip(before_critic, ac.critic.parameters()))
    assert not all(torch.equal(a, b) for a, b in zip(before_actor, ac.actor.parameters()))


def test_world_model_loss_weights_each_term_by_its_scale():
    # The authors' loss_scales: the total is kl + feature * reconstruction + reward * reward + discount * discount,
    # while the logged terms stay unweighted.
    torch.manual_seed(0)
    policy = MWMPolicy(OBS_SPACE, ACTION_SPACE, config=tiny_config(discount_head=True))
    batch = random_batch()
    batch["is_terminal"][0, -1] = 1
    inputs, target = policy.model_inputs(batch["observation"])
    args = (inputs, target, batch["action"], batch["reward"], batch["is_first"], batch["is_terminal"])
    totals, terms = [], []
    for scales in ((1.0, 1.0, 1.0), (2.0, 3.0, 0.5)):
        policy.world_model.config = policy.config.replace(
            reconstruction_scale=scales[0], reward_scale=scales[1], discount_scale=scales[2]
        )
        torch.manual_seed(1)  # the same posterior samples
        loss, _, metrics = policy.world_model.loss(*args)
        parts = [metrics[k].item() for k in ("kl_loss", "reconstruction_loss", "reward_loss", "discount_loss")]
        totals.append(loss.item())
        terms.append(parts)
    np.testing.assert_allclose(terms[0], terms[1], rtol=1e-6)
    kl, reconstruction, reward, discount = terms[0]
    assert min(reconstruction, reward, discount) > 0
    np.testing.assert_allclose(totals[0], kl + reconstruction + reward + discount, rtol=1e-5)
    np.testing.assert_allclose(totals[1], kl + 2.0 * reconstruction + 3.0 * reward + 0.5 * discount, rtol=1e-5)


@pytest.mark.parametrize("value", [-1.0, float("nan"), "2", True])
def test_loss_scales_must_be_numbers_at_least_zero(value):
    with pytest.raises(ValueError, match="reconstruction_scale must be a number"):
        tiny_config(reconstruction_scale=value)


def test_target_critic_hard_copied_every_n_updates():
    policy = MWMPolicy(OBS_SPACE, ACTION_SPACE, config=tiny_config(target_update_every=3))
    ac = policy.actor_critic
    post, _ = policy.world_model_update(random_batch())
    copies = []
    for _ in range(7):
        before = [p.clone() for p in ac.target_critic.parameters()]
        policy.behavior_update(post)
        changed = not all(torch.equal(a, b) for a, b in zip(before, ac.target_critic.parameters()))
        equal_now = all(torch.equal(a, b) for a, b in zip(ac.critic.parameters(), ac.target_critic.parameters()))
        copies.append((changed, equal_now))
    # As in DreamerV2, the copy follows the update on calls 0, 3 and 6 (counted from zero), and only then.
    assert [c for c, _ in copies] == [True, False, False, True, False, False, True]
    assert [e for _, e in copies] == [True, False, False, True, False, False, True]


def test_optimiser_warmup_weight_decay_and_nan_error():
    layer = torch.nn.Linear(3, 3)
    optimizer = ModuleOptimizer("ae", [layer], lr=1e-3, warmup=4, weight_decay=0.5, decay_all=True)
    # The authors' warm-up: lr * updates / warmup, counted before the update (the first update's rate is 0).
    rates = []
    for _ in range(5):
        rates.append(optimizer.current_lr())
        metrics = optimizer.step(layer(torch.ones(1, 3)).sum())
    assert rates == pytest.approx([0.0, 2.5e-4, 5e-4, 7.5e-4, 1e-3])
    assert optimizer.current_lr() == pytest.approx(1e-3) and metrics["ae_lr"].item() == pytest.approx(1e-3)
    assert optimizer.state_dict()["updates"] == 5
    # Decoupled decay halves the weights each step (on top of Adam's tiny step).
    big = torch.nn.Linear(2, 2)
    with torch.no_grad():
        big.weight.fill_(100.0)
    ModuleOptimizer("m", [big], lr=1e-9, weight_decay=0.5).step(big(torch.zeros(1, 2)).sum() + 0 * big.weight.sum())
    assert big.weight.detach().allclose(torch.full((2, 2), 50.0))
    # A NaN loss is skipped on the device (weights, Adam moments and decay untouched) and reported at the check.
    critic = ModuleOptimizer("critic", [layer], lr=1e-3, weight_decay=0.1)
    critic.step(layer(torch.ones(1, 3)).sum())
    before = [p.detach().clone() for p in layer.parameters()]
    moments = [s["exp_avg"].clone() for s in critic.optimizer.state.values()]
    critic.step(layer(torch.full((1, 3), float("nan"))).sum())
    assert all(torch.equal(a, b) for a, b in zip(before, layer.parameters()))
    assert all(torch.equal(a, s["exp_avg"]) for a, s in zip(moments, critic.optimizer.state.values()))
    with pytest.raises(NonFiniteLossError, match="critic loss is nan at critic update 2"):
        critic.raise_if_not_finite()
    critic.raise_if_not_finite()  # the flags were consumed
    critic.step(layer(torch.ones(1, 3)).sum())  # and training can go on
    assert not all(torch.equal(a, b) for a, b in zip(before, layer.parameters()))


def test_optimiser_follows_tensorflow_adam_decay_and_kernel_pattern():
    """Three updates against TensorFlow's Adam written out (epsilon added to sqrt(v) before the bias
    correction), with the weight decay applied to the weights before each step and only to kernels."""

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.dense = torch.nn.Linear(3, 2)
            self.norm = torch.nn.LayerNorm(2)
            self.token = torch.nn.Parameter(torch.full((1, 1, 2), 0.5))

    torch.manual_seed(0)
    net = Net()
    lr, eps, decay, beta1, beta2 = 1e-2, 1e-3, 0.1, 0.9, 0.999
    optimizer = ModuleOptimizer("model", [net], lr=lr, eps=eps, clip=None, weight_decay=decay)
    params = dict(net.named_parameters())
    expected = {name: p.detach().double().clone() for name, p in params.items()}
    m = {name: torch.zeros_like(v) for name, v in expected.items()}
    v = {name: torch.zeros_like(value) for name, value in expected.items()}
    x = torch.randn(4, 3)
    for step in range(1, 4):
        loss = (net.norm(net.dense(x * step)) * net.token[0, 0]).square().sum()
        grads = dict(zip(params, torch.autograd.grad(loss, list(params.values()))))
        optimizer.step((net.norm(net.dense(x * step)) * net.token[0, 0]).square().sum())
        for name, g in grads.items():
            g = g.double()
            if name == "dense.weight":  # the only kernel: biases, the norm's gain and the token are not decayed
                expected[name] *= 1 - decay
            m[name] = beta1 * m[name] + (1 - beta1) * g
            v[name] = beta2 * v[name] + (1 - beta2) * g * g
            lr_t = lr * (1 - beta2**step) ** 0.5 / (1 - beta1**step)
            expected[name] -= lr_t * m[name] / (v[name].sqrt() + eps)
        for name, p in params.items():
            torch.testing.assert_close(p.detach().double(), expected[name], rtol=1e-5, atol=1e-7, msg=name)
    # PyTorch's epsilon is another optimiser: the same updates differ where sqrt(v) is near eps.
    assert ModuleOptimizer("m", [torch.nn.Linear(2, 2)], lr=lr, eps=eps, eps_hat=False).current_eps() == eps
    assert optimizer.current_eps() == pytest.approx(eps / (1 - beta2**4) ** 0.5)


def test_finite_check_reports_the_earliest_bad_update_across_optimisers():
    first, second = torch.nn.Linear(2, 1), torch.nn.Linear(2, 1)
    model = ModuleOptimizer("model", [first], lr=1e-3)
    actor = ModuleOptimizer("actor", [second], lr=1e-3)
    nan = torch.full((1, 2), float("nan"))
    model.step(first(torch.ones(1, 2)).sum())
    actor.step(second(nan).sum())  # actor update 1 goes bad first
    model.step(first(nan).sum())
    with pytest.raises(NonFiniteLossError, match="actor loss is nan at actor update 1"):
        raise_if_not_finite([model, actor])


def test_optimiser_step_does_not_synchronise(monkeypatch):
    """No ``Tensor.item`` / ``bool`` / ``tolist`` during a step: those would wait for a GPU."""
    layer = torch.nn.Linear(3, 3)
    optimizer = ModuleOptimizer("model", [layer], lr=1e-3, weight_decay=1e-2)
    assert optimizer.optimizer.defaults["fused"]

    def forbidden(*args, **kwargs):
        raise AssertionError("host sync inside ModuleOptimizer.step")

    with monkeypatch.context() as patch:
        for name in ("item", "__bool__", "tolist", "__float__", "__int__"):
            patch.setattr(torch.Tensor, name, forbidden)
        optimizer.step(layer(torch.ones(2, 3)).square().sum())
    optimizer.raise_if_not_finite()


def test_autoencoder_learns_a_fixed_batch():
    torch.manual_seed(0)
    config = tiny_config(ae_warmup=10)
    policy = MWMPolicy(OBS_SPACE, ACTION_SPACE, config=config)
    # Structured frames (coloured squares on black) with a reward equal to the square's size.
    frames = torch.zeros(16, 3, 64, 64, dtype=torch.uint8)
    rewards = torch.zeros(16)
    for i in range(16):
        size = 8 + 2 * i
        frames[i, i % 3, 10 : 10 + size, 12 : 12 + size] = 255
        rewards[i] = size / 10
    first = policy.autoencoder_update(frames, rewards)["ae_loss"].item()
    for _ in range(300):
        last = policy.autoencoder_update(frames, rewards)["ae_loss"].item()
    assert last < 0.5 * first


def test_world_model_reward_head_fits_a_short_sequence():
    torch.manual_seed(0)
    policy = MWMPolicy(OBS_SPACE, ACTION_SPACE, config=tiny_config())
    batch = random_batch(batch=2, length=8)
    batch["reward"] = torch.linspace(-2, 2, 8).repeat(2, 1)
    losses = []
    for _ in range(150):
        _, metrics = policy.world_model_update(batch)
        losses.append(metrics["reward_loss"].item())
    assert losses[-1] < 0.1 * losses[0] and losses[-1] < 0.05
    np.testing.assert_array_less(0, np.array(losses))


def test_parameter_count_helper():
    from sb3_mwm.common.utils import format_parameter_counts, parameter_counts

    policy = MWMPolicy(OBS_SPACE, ACTION_SPACE, config=tiny_config())
    counts = parameter_counts(policy)
    assert counts["total"] == count_parameters(policy)
    assert counts["total_without_target"] == counts["total"] - counts["target_critic"]
    assert "autoencoder" in format_parameter_counts(counts)


def test_straight_through_categorical_samples_its_distribution():
    from sb3_mwm.common.distributions import sample_one_hot_straight_through

    torch.manual_seed(0)
    logits = (torch.randn(32) * 2).expand(100_000, 1, 32).clone().requires_grad_(True)
    sample = sample_one_hot_straight_through(logits)  # (N, 1, 32) one-hot
    assert torch.allclose(sample.detach().sum(-1), torch.ones(100_000, 1))
    probs = torch.softmax(logits[0, 0].detach(), -1)
    counts = sample.detach().sum((0, 1))
    chi2 = (((counts - 100_000 * probs) ** 2) / (100_000 * probs)).sum()
    assert chi2 < 70  # 31 degrees of freedom: p < 1e-4 above 70
    (sample * torch.arange(32.0)).sum().backward()  # straight-through: gradients reach the logits
    assert logits.grad is not None and logits.grad.abs().sum() > 0
