"""Our MWM computes what the authors' TensorFlow code computes: every term against a saved record of their side.

``tests/data/reference_tiny.npz`` is the authors' side of the reference check at ``tiny`` size (their initial
weights, batches, random draws, and the metrics, intermediate tensors, gradients and weights of their updates),
written by ``python benchmarks/reference_check/run.py --sizes tiny --golden tests/data/reference_tiny.npz``.
"""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest
import torch

from sb3_mwm.reference import TOLERANCE, authors_names, check, check_config, draw_queues

GOLDEN = pathlib.Path(__file__).parent / "data" / "reference_tiny.npz"


@pytest.fixture(scope="module")
def golden() -> dict[str, np.ndarray]:
    return dict(np.load(GOLDEN))


@pytest.fixture(scope="module")
def rows(golden) -> list[dict]:
    torch.set_num_threads(1)
    return check(golden)


def test_every_term_agrees_with_the_authors_code(rows, golden):
    spec = json.loads(str(golden["meta/spec"]))
    assert spec["size"] == "tiny" and spec["iterations"] == 10
    terms = {row["term"] for row in rows}
    # Every metric and intermediate, the gradient of every parameter and every weight after the last update.
    for term in ("ae/ae_pixel_loss", "ae/ae_reward_loss", "wm/kl_loss", "wm/reconstruction_loss", "wm/reward_loss"):
        assert term in terms
    for term in ("ac/actor_loss", "ac/critic_loss", "ac/actor_entropy", "ac/target", "wm/post_logits", "ac/feat"):
        assert term in terms
    parameters = {row["term"].split("/", 1)[1] for row in rows if row["term"].startswith("grad/")}
    assert len(parameters) >= 100 and "world_model.rssm.gru.layer.bias" in parameters
    assert {row["iteration"] for row in rows} == {0, 1, 9}
    unexplained = [
        (row["term"], row["iteration"], row["rel_error"]) for row in rows if row.get("cause") == "unexplained"
    ]
    assert not unexplained, unexplained
    # The one known cause (the key bias's zero gradient) stays small.
    assert max(row["rel_error"] for row in rows) < 10 * TOLERANCE
    assert max(row["rel_error"] for row in rows if "cause" not in row) <= TOLERANCE


def test_the_check_fails_when_one_epsilon_changes(golden):
    """PyTorch's Adam epsilon in place of TensorFlow's: the AE's first updates (lr warm-up from 0) agree, every
    optimiser's weights then drift."""
    torch.set_num_threads(1)
    rows = check(golden, check_config("tiny").replace(adam_eps_hat=False))
    failed = {row["term"] for row in rows if row.get("cause") == "unexplained"}
    assert "weight/world_model.rssm.gru.layer.weight" in failed and "ac/actor_loss" in failed


def test_the_check_fails_when_the_gru_norm_changes(golden, monkeypatch):
    """The GRU's LayerNorm epsilon 1e-3 (TensorFlow's ``batch_normalization`` in the authors' code) as 1e-5."""
    from sb3_mwm.common import rssm

    original = rssm.LayerNormGRUCell.__init__

    def init(self, *args, **kwargs):
        original(self, *args, **kwargs)
        self.norm.eps = 1e-5

    monkeypatch.setattr(rssm.LayerNormGRUCell, "__init__", init)
    rows = check(golden)
    failed = {row["term"] for row in rows if row.get("cause") == "unexplained"}
    assert "wm/deter" in failed and "wm/kl_loss" in failed


def test_weight_names_and_draws_cover_both_sides(golden):
    """Every authors' variable is some parameter's (the actor's mean and std layers are one of ours), and every
    draw they made is replayed (the unmasked pass's sorted noise excepted)."""
    from sb3_mwm.reference import build_policy

    policy = build_policy(check_config("tiny"))
    names = [n for n, _ in policy.named_parameters()]  # the target critic's too
    theirs = {k.removeprefix("weights/init/") for k in golden if k.startswith("weights/init/")}
    mapped = [tf for name in names for tf in authors_names(name)]
    assert sorted(mapped) == sorted(theirs)
    assert authors_names("actor_critic.actor.net.out.weight") == ["actor/out/out/kernel", "actor/out/std/kernel"]
    queues = draw_queues(golden)
    assert set(queues) == {"mask", "onehot", "trunc_normal"} and len(queues["mask"]) == 10
