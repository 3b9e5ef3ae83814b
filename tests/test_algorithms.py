"""MWM and DreamerV2 through the Stable-Baselines3 API: construction, learning, callbacks, logging, saving."""

import json
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure

import sb3_mwm  # noqa: F401
from sb3_mwm import MWM, DreamerV2, DreamerV2Policy, MWMPolicy
from sb3_mwm.common.optim import NonFiniteLossError
from tests.helpers import deterministic_actions
from tests.pointmass import PixelPointMass

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Small enough that a learn() call with a few training iterations takes seconds.
FAST = dict(preset="tiny", learning_starts=60, ae_init_updates=3, batch_length=8, batch_size=4, ae_batch_size=16)


ALGOS = [MWM, DreamerV2]
algos = pytest.mark.parametrize("algo", ALGOS, ids=["mwm", "dreamerv2"])


def fast_model(algo=MWM, env=None, **kwargs):
    fast = {**FAST, "pretrain_updates": 3} if algo is DreamerV2 else FAST  # DreamerV2 pretrains 100 by default
    return algo(env if env is not None else PixelPointMass(episode_length=20), **{**fast, "seed": 0, **kwargs})


def test_dreamerv2_pretrains_once_after_the_prefill_and_not_again_after_loading(tmp_path):
    model = fast_model(DreamerV2, pretrain_updates=7, train_every=5)
    model.learn(60)  # the prefill only: no update yet
    assert model.n_pretrain_updates == 0 and model.n_model_updates == 0
    model.learn(10, reset_num_timesteps=False)  # 7 pretraining updates, then 2 iterations
    assert model.n_pretrain_updates == 7 and model.n_model_updates == 7 + 2 and model.n_behavior_updates == 9
    model.save(tmp_path / "model")
    loaded = DreamerV2.load(tmp_path / "model", env=PixelPointMass(episode_length=20))
    loaded.replay_buffer = model.replay_buffer  # as load_replay_buffer would restore it
    loaded.learn(10, reset_num_timesteps=False)
    assert loaded.n_pretrain_updates == 7 and loaded.n_model_updates == 9 + 2
    assert MWM(PixelPointMass(), preset="tiny", _init_setup_model=False).config.pretrain_updates == 0


def ae_updates(model):
    """Autoencoder updates of an MWM model; DreamerV2 has none."""
    return getattr(model, "n_ae_updates", 0)


def test_construction_forms_and_presets():
    model = MWM("MetaWorldReach-v2", preset="tiny")
    assert isinstance(model.policy, MWMPolicy) and model.config.preset == "tiny"
    assert model.observation_space.shape == (3, 64, 64)  # SB3 transposes images to channel-first
    assert MWM("MWMPolicy", PixelPointMass(), preset="tiny").policy_class is MWMPolicy
    assert MWM(MWMPolicy, env=PixelPointMass(), preset="tiny").policy_class is MWMPolicy
    # The suite preset follows the env id; SB3's arguments default to it and override it.
    dmc = MWM(gym.make("DMCCartpoleSwingup-v0"), _init_setup_model=False)
    assert dmc.config.preset == "dmc" and dmc.batch_size == 16 and not dmc.config.prioritize_ends
    push = MWM("MetaWorldPush-v2", _init_setup_model=False)
    assert (push.config.preset, push.batch_size, push.learning_starts, push.train_freq) == (
        "metaworld",
        50,
        5000,
        5,
    )
    assert MWM("MetaWorldPush-v2", batch_size=7, _init_setup_model=False).config.batch_size == 7
    with pytest.raises(TypeError, match="Unknown MWM option"):
        MWM("MetaWorldReach-v2", preset="tiny", mask_ration=0.5)
    dreamer = DreamerV2("MetaWorldReach-v2", preset="tiny")
    assert isinstance(dreamer.policy, DreamerV2Policy) and not hasattr(dreamer.policy, "autoencoder")
    # DreamerV2's own settings over the preset (tiny keeps its raised learning rates); the user's overrides win.
    config = dreamer.config
    assert config.img_in_activation and config.free_bits == 0.0 and config.reward_dist == "gaussian"
    assert config.reward_norm_momentum is None and config.actor_std_form == "dreamerv2"
    assert config.pretrain_updates == 100 and config.actor_lr == config.critic_lr == 3e-4
    paper = DreamerV2("MetaWorldReach-v2", _init_setup_model=False).config
    assert paper.actor_lr == paper.critic_lr == 8e-5 and paper.cnn_depth == 48
    small = DreamerV2("MetaWorldReach-v2", preset="small", _init_setup_model=False).config
    assert small.cnn_depth == 24 and small.actor_lr == 8e-5  # half the paper's depth, as MWM's widths halve
    assert (
        not dreamer.config.free_bits_per_element
        and not MWM("MetaWorldReach-v2", preset="tiny").config.img_in_activation
    )
    assert DreamerV2("DreamerV2Policy", PixelPointMass(), preset="tiny", free_bits=0.5).config.free_bits == 0.5


def test_paper_size_models_build_for_push():
    model = MWM("MetaWorldPush-v2")
    total = sum(p.numel() for p in model.policy.parameters())
    assert 23e6 <= total <= 27.5e6 and model.replay_buffer is None  # replay allocated on first learn
    dreamer = DreamerV2("MetaWorldPush-v2")
    assert abs(sum(p.numel() for p in dreamer.policy.parameters()) - 33.2e6) < 0.3e6  # the paper's 33.2 M


class _Stop(BaseCallback):
    def __init__(self, at):
        super().__init__()
        self.at = at

    def _on_step(self):
        return self.num_timesteps < self.at


@algos
def test_learn_with_two_envs_callbacks_logger_and_tensorboard(algo, tmp_path):
    env = make_vec_env(lambda: PixelPointMass(episode_length=20), n_envs=2, seed=0)
    model = fast_model(algo, env, tensorboard_log=str(tmp_path / "tb"))
    model.set_logger(configure(str(tmp_path / "log"), ["csv", "tensorboard"]))
    checkpoint = CheckpointCallback(save_freq=50, save_path=str(tmp_path / "ckpt"), name_prefix="mwm")
    evaluation = EvalCallback(
        PixelPointMass(episode_length=20), eval_freq=60, n_eval_episodes=2, log_path=str(tmp_path / "eval"), verbose=0
    )
    model.learn(160, callback=[checkpoint, evaluation], log_interval=1)
    assert model.num_timesteps == 160 and model.n_model_updates > 0
    if algo is MWM:
        assert model.ae_initialized and model.n_ae_updates == 3 + model.n_model_updates
    assert list((tmp_path / "ckpt").glob("mwm_*_steps.zip"))
    assert evaluation.evaluations_results and len(evaluation.evaluations_successes[0]) == 2
    header = (tmp_path / "log" / "progress.csv").read_text().splitlines()[0].split(",")
    # the last initialisation / pretraining update's metrics, logged under their prefix
    keys = ["train/ae_loss", "train/time_ae_ms", "train/init_ae_loss"] if algo is MWM else ["train/pretrain_model_loss"]
    keys += ["train/model_loss", "train/kl", "train/actor_loss", "train/critic_loss", "train/actor_entropy"]
    keys += ["train/imagined_return", "train/time_model_ms", "train/time_behavior_ms", "train/model_grad_norm"]
    for key in [*keys, "time/fps", "rollout/success_rate"]:
        assert key in header, key
    assert list((tmp_path / "log").glob("events.out.tfevents.*"))
    # Every stored window is still a valid sequence of one env.
    batch = model.replay_buffer.sample(8, 8)
    assert batch.observation.dtype == np.uint8 and batch.is_first[:, 0].all()


def test_update_times_logged_as_the_mean_since_the_last_dump(tmp_path):
    model = fast_model()
    model.set_logger(configure(str(tmp_path), ["csv"]))
    for ms in (10.0, 20.0, 60.0):  # three one-iteration train() calls between two dumps
        model._record({}, {"model": ms}, 1)
    model.logger.dump(1)
    model._record({}, {"model": 50.0}, 2)  # a call of two iterations: 25 ms each
    model.logger.dump(2)
    rows = (tmp_path / "progress.csv").read_text().splitlines()
    column = rows[0].split(",").index("train/time_model_ms")
    assert [float(row.split(",")[column]) for row in rows[1:]] == [30.0, 25.0]


@algos
def test_callback_returning_false_stops_training(algo):
    model = fast_model(algo)
    model.learn(500, callback=_Stop(at=30))
    assert model.num_timesteps == 30 and model.n_model_updates == 0
    assert model.replay_buffer.count[0] == 30 + 2  # every step, the last one included, and two reset frames


def test_metaworld_reach_learns_briefly_and_logs_success(tmp_path):
    env = gym.make("MetaWorldReach-v2", fast_render=True)
    model = MWM(env, **{**FAST, "learning_starts": 250}, seed=0)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(260, log_interval=1)
    header = (tmp_path / "progress.csv").read_text().splitlines()[0]
    assert "rollout/success_rate" in header and model.n_model_updates > 0
    env.close()


@algos
def test_predict_carries_the_rssm_state_and_evaluate_policy_works(algo):
    model = fast_model(algo)
    model.learn(80)
    env = PixelPointMass(episode_length=20)
    obs, _ = env.reset(seed=0)
    torch.manual_seed(0)
    action, state = model.predict(obs, deterministic=True)
    assert action.shape == (2,) and np.all(np.abs(action) <= 1)
    deter, stoch, prev_action = state
    assert deter.shape == (1, model.config.deter) and prev_action.shape == (1, 2)
    again, state2 = model.predict(obs, state=state, episode_start=np.array([False]), deterministic=True)
    assert not np.allclose(state2[0], deter)  # the state moved on
    torch.manual_seed(0)
    fresh, _ = model.predict(obs, state=state, episode_start=np.array([True]), deterministic=True)
    np.testing.assert_allclose(fresh, action, atol=1e-6)  # episode_start resets to the initial state
    batch_obs = np.stack([obs, obs, obs])
    actions, states = model.predict(batch_obs, deterministic=True)
    assert actions.shape == (3, 2) and states[0].shape[0] == 3
    mean_return, _ = evaluate_policy(model, PixelPointMass(episode_length=20), n_eval_episodes=2, warn=False)
    assert np.isfinite(mean_return)


@algos
def test_deterministic_predict_repeats_and_the_authors_protocol_samples_the_posterior(algo):
    obs, _ = PixelPointMass(episode_length=20).reset(seed=0)
    model = fast_model(algo)  # untrained: a near-uniform posterior, so two samples differ
    # SB3's contract: deterministic=True repeats, with no seeding (the posterior's mode, the actor's mode).
    runs = [model.predict(obs, deterministic=True) for _ in range(3)]
    assert all(np.array_equal(runs[0][0], a) and np.array_equal(runs[0][1][1], s[1]) for a, s in runs[1:])
    # The authors' protocol by name: the posterior sampled (repeats only with torch seeded).
    stochs = [model.predict(obs, deterministic=True, sample_posterior=True)[1][1] for _ in range(3)]
    assert not all(np.array_equal(stochs[0], other) for other in stochs[1:])
    torch.manual_seed(5)
    first = model.predict(obs, deterministic=True, sample_posterior=True)
    torch.manual_seed(5)
    again = model.predict(obs, deterministic=True, sample_posterior=True)
    assert np.array_equal(first[0], again[0]) and np.array_equal(first[1][1], again[1][1])
    # A model configured with the authors' eval_state_mean=False samples by default.
    authors = fast_model(algo, eval_state_mean=False)
    stochs = [authors.predict(obs, deterministic=True)[1][1] for _ in range(3)]
    assert not all(np.array_equal(stochs[0], other) for other in stochs[1:])
    # Exploration samples the posterior either way.
    explore = [model.predict(obs, deterministic=False)[1][1] for _ in range(3)]
    assert not all(np.array_equal(explore[0], other) for other in explore[1:])


def test_seeded_rollout_repeats_and_leaves_the_callers_generator_alone():
    from sb3_mwm.common.visuals import rollout

    model = fast_model(MWM)
    torch.manual_seed(1)
    expected = torch.rand(1)
    torch.manual_seed(1)
    first = rollout(model, PixelPointMass(episode_length=10), episodes=2, seed=7)
    assert torch.equal(torch.rand(1), expected)  # an evaluation does not shift training's draws
    again = rollout(model, PixelPointMass(episode_length=10), episodes=2, seed=7)
    assert all(np.array_equal(a["actions"], b["actions"]) for a, b in zip(first, again))


def test_predict_refuses_frames_that_are_not_uint8():
    model = fast_model(MWM)  # untrained: predict needs no learning
    obs, _ = PixelPointMass(episode_length=20).reset(seed=0)
    for wrong in (obs.astype(np.float32) / 255, obs.astype(np.float64), obs.astype(np.int64)):
        with pytest.raises(ValueError, match=r"expected uint8 frames .*64x64x3"):
            model.predict(wrong)
        with pytest.raises(ValueError, match="expected uint8"):
            model.predict(np.stack([wrong, wrong]))
    action, _ = model.predict(obs)  # the env's own frames still work
    assert action.shape == (2,)


def test_actions_rescaled_to_the_env_bounds():
    class Wide(PixelPointMass):
        def __init__(self):
            super().__init__(episode_length=20)
            self.action_space = spaces.Box(-3, 5, (2,), np.float32)

        def step(self, action):
            assert np.all(action >= -3) and np.all(action <= 5)
            return super().step((np.asarray(action) - 1) / 4)

    model = fast_model(MWM, Wide())
    model.learn(80)
    assert model.replay_buffer.data["action"][: model.replay_buffer.count[0]].min() >= -1
    action, _ = model.predict(Wide().reset(seed=0)[0])
    assert np.all(action >= -3) and np.all(action <= 5)


_LOAD_AND_ACT = """
import json, sys, torch
sys.path.insert(0, {root!r})
import sb3_mwm
from tests.helpers import deterministic_actions
from tests.pointmass import PixelPointMass
model = getattr(sb3_mwm, {algo!r}).load({path!r}, env=PixelPointMass(episode_length=20))
torch.manual_seed(0)
print(json.dumps(deterministic_actions(model)))
"""


@algos
def test_save_load_in_a_new_process_gives_identical_actions_and_optimisers(algo, tmp_path):
    model = fast_model(algo)
    model.learn(100)
    path = str(tmp_path / "model.zip")
    model.save(path)
    code = _LOAD_AND_ACT.format(root=ROOT, path=path, algo=algo.__name__)
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout.strip().splitlines()[-1]) == deterministic_actions(model)
    loaded = algo.load(path, env=PixelPointMass(episode_length=20))
    assert len(model.policy.optimizer_names()) == (4 if algo is MWM else 3)
    for name in model.policy.optimizer_names():
        mine, theirs = getattr(model.policy, name).state_dict(), getattr(loaded.policy, name).state_dict()
        assert mine["updates"] == theirs["updates"] > 0
        for a, b in zip(mine["adam"]["state"].values(), theirs["adam"]["state"].values()):
            assert torch.equal(a["exp_avg"], b["exp_avg"]) and torch.equal(a["exp_avg_sq"], b["exp_avg_sq"])
    assert torch.equal(
        model.policy.actor_critic.reward_normalizer.magnitude, loaded.policy.actor_critic.reward_normalizer.magnitude
    )
    assert loaded.n_model_updates == model.n_model_updates and ae_updates(loaded) == ae_updates(model)
    if algo is MWM:
        assert loaded.ae_initialized
    assert int(loaded.policy.actor_critic.critic_updates) == int(model.policy.actor_critic.critic_updates)


@algos
def test_resume_continues_the_schedule(algo, tmp_path):
    model = fast_model(algo)
    model.learn(100)
    model.save(tmp_path / "model")
    model.save_replay_buffer(tmp_path / "replay")
    rows_before = int(model.replay_buffer.count[0])
    ae_before, model_before = ae_updates(model), model.n_model_updates

    offline = algo.load(tmp_path / "model")  # no env: the replay still loads, e.g. to read it offline
    offline.load_replay_buffer(tmp_path / "replay")
    assert int(offline.replay_buffer.count[0]) == rows_before
    loaded = algo.load(tmp_path / "model", env=PixelPointMass(episode_length=20))
    loaded.load_replay_buffer(tmp_path / "replay")
    sampled_randomly = []
    original = loaded.action_space.sample
    loaded.action_space.sample = lambda: sampled_randomly.append(1) or original()
    loaded.learn(40, reset_num_timesteps=False)
    assert loaded.num_timesteps == 140
    assert not sampled_randomly  # no second exploration phase
    new_iterations = loaded.n_model_updates - model_before
    assert new_iterations > 0
    if algo is MWM:
        assert loaded.n_ae_updates - ae_before == new_iterations  # no second AE initialisation
    buffer = loaded.replay_buffer
    assert buffer.count[0] == rows_before + 2 + 40  # the env was reset: 40 steps in two new 20-step episodes
    assert buffer.data["is_first"][rows_before, 0]  # ... flagged, so no window crosses silently


@algos
def test_ctrl_c_leaves_a_model_that_can_be_saved(algo, tmp_path):
    class Interrupt(BaseCallback):
        def _on_step(self):
            if self.num_timesteps == 70:
                raise KeyboardInterrupt
            return True

    model = fast_model(algo)
    with pytest.raises(KeyboardInterrupt):
        model.learn(200, callback=Interrupt())
    model.save(tmp_path / "interrupted")
    model.save_replay_buffer(tmp_path / "replay")
    loaded = algo.load(tmp_path / "interrupted", env=PixelPointMass(episode_length=20))
    assert loaded.num_timesteps == 70
    with pytest.raises(ValueError, match="load_replay_buffer"):
        loaded.learn(20, reset_num_timesteps=False)  # training needs the replay back
    loaded.load_replay_buffer(tmp_path / "replay")
    loaded.learn(20, reset_num_timesteps=False)
    assert loaded.n_model_updates > model.n_model_updates


@algos
def test_nan_loss_stops_with_the_loss_name_and_update_number(algo):
    class NanReward(PixelPointMass):
        def step(self, action):
            obs, reward, terminated, truncated, info = super().step(action)
            return obs, float("nan"), terminated, truncated, info

    model = fast_model(algo, NanReward(episode_length=20))
    first = "ae" if algo is MWM else "model"  # the first loss to see the reward
    with pytest.raises(NonFiniteLossError, match=f"The {first} loss is nan at {first} update 1"):
        model.learn(100)


class _Discrete(PixelPointMass):
    def __init__(self):
        super().__init__()
        self.action_space = spaces.Discrete(3)


class _Sized(PixelPointMass):
    def __init__(self, shape):
        super().__init__()
        self.observation_space = spaces.Box(0, 255, shape, np.uint8)


class _DictObs(PixelPointMass):
    def __init__(self, key):
        super().__init__()
        self.observation_space = spaces.Dict({key: spaces.Box(0, 255, (64, 64, 3), np.uint8)})


@pytest.mark.parametrize(
    "env, message",
    [
        (lambda: gym.make("Pendulum-v1"), "learns from 64x64 RGB images"),
        (lambda: _DictObs("pixels"), "Dict without an 'image' entry"),
        (lambda: _Sized((84, 84, 3)), "ResizeObservation"),
        (lambda: _Sized((64, 64, 1)), "64x64x3"),
        (lambda: _Discrete(), "continuous \\(Box\\) action space"),
    ],
)
@algos
def test_bad_input_is_a_clear_error(algo, env, message):
    with pytest.raises(ValueError, match=message):
        algo(env(), preset="tiny")


def test_dict_observations_with_an_image_key():
    class DictEnv(PixelPointMass):
        def __init__(self):
            super().__init__(episode_length=20)
            self.observation_space = spaces.Dict({"image": spaces.Box(0, 255, (64, 64, 3), np.uint8)})

        def reset(self, **kwargs):
            obs, info = super().reset(**kwargs)
            return {"image": obs}, info

        def step(self, action):
            obs, *rest = super().step(action)
            return {"image": obs}, *rest

    model = fast_model(MWM, DictEnv())
    model.learn(70)
    assert model.n_model_updates > 0
    action, _ = model.predict(DictEnv().reset(seed=0)[0])
    assert action.shape == (2,)


@algos
def test_device_resident_replay_trains_like_the_host_replay(algo):
    """``replay_storage="device"`` (a GPU-resident replay; here on the CPU) trains the same model."""
    import torch

    results = []
    for storage in ("memory", "device"):
        model = fast_model(algo, replay_storage=storage)
        model.learn(80)
        results.append(torch.nn.utils.parameters_to_vector(model.policy.parameters()).detach())
    assert model.replay_buffer.storage == "device" and model.n_model_updates > 0
    torch.testing.assert_close(results[0], results[1])
