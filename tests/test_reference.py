"""Our MWM and DreamerV2 compute what the TensorFlow code they follow computes: every term against saved records.

``tests/data/reference_<method>_tiny.npz`` is the authors' side of the reference check at ``tiny`` size (MWM:
``younggyoseo/MWM``; DreamerV2: ``danijar/dreamerv2``): their initial weights, batches and random draws, and the
metrics, intermediate tensors, gradients and weights of their updates. Rebuilt by ``python
benchmarks/reference_check/run.py --algos <method> --sizes tiny --golden tests/data/reference_<method>_tiny.npz``.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest
import torch

from sb3_mwm.reference import TOLERANCE, authors_names, build_policy, check, check_config, draw_queues

DATA = pathlib.Path(__file__).parent / "data"


@pytest.fixture(scope="module", params=["mwm", "dreamerv2"])
def golden(request) -> tuple[str, dict[str, np.ndarray]]:
    return request.param, dict(np.load(DATA / f"reference_{request.param}_tiny.npz"))


@pytest.fixture(scope="module")
def rows(golden) -> list[dict]:
    torch.set_num_threads(1)
    return check(golden[1])


def unexplained(rows: list[dict]) -> set[str]:
    return {row["term"] for row in rows if row.get("cause") == "unexplained"}


def test_every_term_agrees_with_the_authors_code(golden, rows):
    algo, arrays = golden
    spec = json.loads(str(arrays["meta/spec"]))
    assert (spec["code"], spec["size"], spec["iterations"]) == (algo, "tiny", 10)
    terms = {row["term"] for row in rows}
    # The losses, the filtering and imagination, every parameter's gradient and every weight after the last update.
    expected = {"wm/kl_loss", "wm/reconstruction_loss", "wm/reward_loss", "ac/actor_loss", "ac/critic_loss"}
    expected |= {"ac/actor_entropy", "ac/target", "wm/post_logits", "wm/prior_logits", "ac/feat", "ac/reward"}
    if algo == "mwm":
        expected |= {"ae/ae_pixel_loss", "ae/ae_reward_loss"}
    assert expected <= terms
    parameters = dict(build_policy(check_config("tiny", algo), algo).named_parameters())
    assert {row["term"] for row in rows if row["term"].startswith("grad/")} == {
        f"grad/{n}" for n, p in parameters.items() if p.requires_grad
    }
    assert {row["term"] for row in rows if row["term"].startswith("weight/") and row["iteration"] == 9} == {
        f"weight/{n}" for n in parameters
    }
    assert {row["iteration"] for row in rows} == {0, 1, 9}
    assert not unexplained(rows), [(r["term"], r["iteration"], r["rel_error"]) for r in rows if "cause" in r]
    assert max(row["rel_error"] for row in rows if "cause" not in row) <= TOLERANCE
    assert max(row["rel_error"] for row in rows) < 10 * TOLERANCE  # the one known cause stays small


def test_the_check_fails_when_one_epsilon_changes(golden):
    """PyTorch's Adam epsilon in place of TensorFlow's: every optimiser's weights drift from the first update on."""
    algo, arrays = golden
    torch.set_num_threads(1)
    failed = unexplained(check(arrays, check_config("tiny", algo).replace(adam_eps_hat=False)))
    assert "weight/world_model.rssm.gru.layer.weight" in failed and "ac/actor_loss" in failed


def test_the_check_fails_when_the_gru_norm_changes(golden, monkeypatch):
    """The GRU's LayerNorm epsilon 1e-3 (both TensorFlow codes) as PyTorch's default 1e-5."""
    from sb3_mwm.common import rssm

    original = rssm.LayerNormGRUCell.__init__

    def init(self, *args, **kwargs):
        original(self, *args, **kwargs)
        self.norm.eps = 1e-5

    monkeypatch.setattr(rssm.LayerNormGRUCell, "__init__", init)
    failed = unexplained(check(golden[1]))
    assert "wm/deter" in failed and "wm/kl_loss" in failed


def test_the_check_fails_when_the_critic_loss_changes(golden):
    """MWM's squared error and DreamerV2's half of it are told apart."""
    algo, arrays = golden
    other = {"mwm": "gaussian", "dreamerv2": "mse"}[algo]
    failed = unexplained(check(arrays, check_config("tiny", algo).replace(critic_dist=other)))
    assert "ac/critic_loss" in failed and "weight/actor_critic.critic.net.out.weight" in failed


def test_weight_names_and_draws_cover_both_sides(golden):
    """Every authors' variable is one of our parameters' (the actor's mean and std layers are one of ours), and
    every draw they made is replayed (the unmasked pass's sorted noise excepted)."""
    algo, arrays = golden
    policy = build_policy(check_config("tiny", algo), algo)
    mapped = [tf for name, _ in policy.named_parameters() for tf in authors_names(name, algo)]  # target critic too
    theirs = [k.removeprefix("weights/init/") for k in arrays if k.startswith("weights/init/")]
    assert sorted(mapped) == sorted(theirs)
    assert authors_names("actor_critic.actor.net.out.weight", algo) == ["actor/out/out/kernel", "actor/out/std/kernel"]
    queues = draw_queues(arrays)
    sites = {"mask", "onehot", "trunc_normal"} if algo == "mwm" else {"onehot", "trunc_normal"}
    assert set(queues) == sites and len(queues["trunc_normal"]) == 10 * check_config("tiny", algo).horizon
