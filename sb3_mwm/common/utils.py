"""Helpers for reports: parameter counts of a model's components."""

from __future__ import annotations

from torch import nn

from sb3_mwm.common.layers import count_parameters


def parameter_counts(model) -> dict[str, int]:
    """Parameters per component of an MWM/DreamerV2 model or policy, with totals.

    ``total`` counts every network including the target critic; ``total_without_target`` leaves the
    target critic out (the figure the authors' code reports).
    """
    policy = getattr(model, "policy", model)
    components: dict[str, nn.Module] = {}
    if hasattr(policy, "autoencoder"):
        components["autoencoder"] = policy.autoencoder
    world_model, actor_critic = policy.world_model, policy.actor_critic
    components.update(
        {
            "world_model.encoder": world_model.encoder,
            "world_model.rssm": world_model.rssm,
            "world_model.decoder": world_model.decoder,
            "world_model.heads": nn.ModuleList(
                [m for m in (world_model.reward_head, world_model.discount_head) if m is not None]
            ),
            "actor": actor_critic.actor,
            "critic": actor_critic.critic,
            "target_critic": actor_critic.target_critic,
        }
    )
    counts = {name: count_parameters(module) for name, module in components.items()}
    counts["total"] = sum(counts.values())
    counts["total_without_target"] = counts["total"] - counts["target_critic"]
    return counts


def format_parameter_counts(counts: dict[str, int]) -> str:
    """A two-column text table of :func:`parameter_counts`, in millions."""
    width = max(map(len, counts))
    return "\n".join(f"{name:<{width}}  {value / 1e6:8.2f} M" for name, value in counts.items())
