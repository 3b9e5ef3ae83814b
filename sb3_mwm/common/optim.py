"""Adam with the authors' extras: global-norm clipping, decoupled weight decay, linear warm-up."""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn


class NonFiniteLossError(FloatingPointError):
    """A loss became NaN or infinite: training stops before the optimiser applies it."""


class ModuleOptimizer:
    """One optimiser of the four (autoencoder, world model, actor, critic).

    Follows the authors' ``tfutils.Optimizer``: Adam, then global-norm clipping, then weight decay
    applied as ``p *= 1 - weight_decay`` after each step (decoupled and not scaled by the learning
    rate), optionally only on weight matrices (the ``kernel`` pattern). The learning rate ramps up
    linearly over ``warmup`` updates. Exposes ``state_dict`` / ``load_state_dict`` so SB3 saves it.

    :param name: name used in metrics and errors (``"ae"``, ``"model"``, ``"actor"``, ``"critic"``).
    :param modules: the modules whose parameters this optimiser owns.
    :param lr: learning rate.
    :param eps: Adam epsilon.
    :param clip: global gradient-norm clip (``None`` or 0 for none).
    :param weight_decay: decoupled decay factor per update.
    :param decay_all: decay every parameter (the autoencoder) instead of weight matrices only.
    :param warmup: linear learning-rate warm-up length in updates (0 for none).
    :param check_finite: stop with :class:`NonFiniteLossError` when a loss is NaN or infinite.
    """

    def __init__(
        self,
        name: str,
        modules: Iterable[nn.Module],
        lr: float,
        eps: float = 1e-5,
        clip: float | None = 100.0,
        weight_decay: float = 0.0,
        decay_all: bool = False,
        warmup: int = 0,
        check_finite: bool = True,
    ):
        self.name = name
        self.params = [p for m in modules for p in m.parameters() if p.requires_grad]
        if not self.params:
            raise ValueError(f"optimiser {name!r} got no trainable parameters")
        self.decay_params = [p for p in self.params if decay_all or p.ndim >= 2]
        self.lr, self.clip, self.weight_decay, self.warmup = lr, clip, weight_decay, warmup
        self.check_finite = check_finite
        self.optimizer = torch.optim.Adam(self.params, lr=lr, eps=eps)
        self.updates = 0

    def current_lr(self) -> float:
        """Learning rate of the next update (after warm-up: ``lr``)."""
        if self.warmup <= 0:
            return self.lr
        return self.lr * min(1.0, (self.updates + 1) / self.warmup)

    def step(self, loss: torch.Tensor) -> dict[str, torch.Tensor]:
        """Backpropagate ``loss`` into this optimiser's parameters and apply one update."""
        if self.check_finite and not bool(torch.isfinite(loss.detach())):
            raise NonFiniteLossError(
                f"The {self.name} loss is {loss.item()} at {self.name} update {self.updates + 1}: "
                "training stopped before applying it (parameters are unchanged by this update). "
                "Lower the learning rate, check the rewards for NaN/inf, or disable mixed precision."
            )
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grads = [p.grad for p in self.params if p.grad is not None]
        if self.clip:
            grad_norm = nn.utils.clip_grad_norm_(self.params, self.clip, foreach=True)
        else:
            grad_norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
        lr = self.current_lr()
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.optimizer.step()
        if self.weight_decay:
            with torch.no_grad():
                torch._foreach_mul_(self.decay_params, 1.0 - self.weight_decay)
        self.updates += 1
        return {f"{self.name}_grad_norm": grad_norm.detach(), f"{self.name}_lr": torch.tensor(lr)}

    def zero_grad(self) -> None:
        """Drop the gradients of this optimiser's parameters."""
        self.optimizer.zero_grad(set_to_none=True)

    def state_dict(self) -> dict:
        """Adam's state and the update counter (which drives the warm-up)."""
        return {"adam": self.optimizer.state_dict(), "updates": self.updates}

    def load_state_dict(self, state: dict, strict: bool = True) -> None:
        """Restore what :meth:`state_dict` returned (``strict`` is accepted for SB3's ``set_parameters``)."""
        self.optimizer.load_state_dict(state["adam"])
        self.updates = int(state["updates"])
