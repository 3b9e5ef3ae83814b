"""Adam as the authors' TensorFlow code runs it: global-norm clipping, decoupled weight decay, linear warm-up.

Updates never synchronise the host with the device. Whether a loss (and its gradients) were finite
is kept on the device; a non-finite update is skipped there (fused Adam's ``found_inf``, the same
mechanism as AMP's gradient scaler), and :func:`raise_if_not_finite` reads all pending flags with
one transfer, once per training call, and raises :class:`NonFiniteLossError` for the first bad update.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable
from dataclasses import dataclass

import torch
from torch import nn

_sequence = itertools.count()  # orders updates across optimisers, to report the first bad one


class NonFiniteLossError(FloatingPointError):
    """A loss (or its gradients) became NaN or infinite: training stops; that update was not applied."""


@dataclass
class _Pending:
    sequence: int
    update: int
    finite: torch.Tensor  # 0-dim bool on the device
    loss: torch.Tensor  # 0-dim, detached
    loss_finite: torch.Tensor


class ModuleOptimizer:
    """One optimiser of the four (autoencoder, world model, actor, critic).

    Follows the authors' ``tfutils.Optimizer`` on TensorFlow's Adam: global-norm clipping, then weight
    decay ``p *= 1 - weight_decay`` on the weights before the Adam step (decoupled and not scaled by the
    learning rate), optionally only on weight matrices and conv kernels (the ``kernel`` pattern: no
    biases, norms or learned tokens), then Adam with TensorFlow's epsilon, which is added to
    ``sqrt(v)`` before the bias correction ("epsilon hat"; in PyTorch's form ``eps / sqrt(1 - beta2^t)``
    at step t, ~30x ``eps`` at the first step). The learning rate ramps up linearly from 0 over
    ``warmup`` updates (``lr * updates / warmup``, counted before the update: the first update's rate
    is 0). Exposes ``state_dict`` / ``load_state_dict`` so SB3 saves it.

    :param name: name used in metrics and errors (``"ae"``, ``"model"``, ``"actor"``, ``"critic"``).
    :param modules: the modules whose parameters this optimiser owns.
    :param lr: learning rate.
    :param eps: Adam epsilon.
    :param eps_hat: ``eps`` in TensorFlow's form (above); ``False``: PyTorch's (added after the bias correction).
    :param clip: global gradient-norm clip (``None`` or 0 for none).
    :param weight_decay: decoupled decay factor per update.
    :param decay_all: decay every parameter (the autoencoder) instead of weight matrices and kernels only.
    :param warmup: linear learning-rate warm-up length in updates (0 for none).
    :param check_finite: skip non-finite updates and report them (see :func:`raise_if_not_finite`).
    :param grad_scaling: scale the loss with a ``torch.amp.GradScaler`` (fp16 autocast); overflowing
        gradients then skip the update and lower the scale silently, as AMP does.
    """

    max_pending = 1000  # pending finite flags before an automatic check (bounds memory without a caller)

    def __init__(
        self,
        name: str,
        modules: Iterable[nn.Module],
        lr: float,
        eps: float = 1e-5,
        clip: float | None = 100.0,
        eps_hat: bool = True,
        weight_decay: float = 0.0,
        decay_all: bool = False,
        warmup: int = 0,
        check_finite: bool = True,
        grad_scaling: bool = False,
    ):
        self.name = name
        named = [(key, p) for m in modules for key, p in m.named_parameters() if p.requires_grad]
        self.params = [p for _, p in named]
        if not self.params:
            raise ValueError(f"optimiser {name!r} got no trainable parameters")
        # TensorFlow's `kernel`s are the dense layers' matrices and the convs' filters: `weight`s of two or
        # more dimensions (a LayerNorm's weight is its gain, a learned token is no kernel).
        self.decay_params = [p for key, p in named if decay_all or (key.endswith("weight") and p.ndim >= 2)]
        self.lr, self.clip, self.weight_decay, self.warmup = lr, clip, weight_decay, warmup
        self.eps, self.eps_hat = eps, eps_hat
        self.check_finite = check_finite
        self.grad_scaling = grad_scaling
        self.scaler: torch.amp.GradScaler | None = None  # built on the first step, on the loss's device
        self._scaler_state: dict | None = None
        # Fused Adam: one kernel for every parameter, and it honours ``found_inf`` without a host sync.
        self.optimizer = torch.optim.Adam(self.params, lr=lr, eps=eps, fused=_fused_supported(self.params))
        self.updates = 0
        self.pending: list[_Pending] = []

    def current_lr(self) -> float:
        """Learning rate of the next update (after warm-up: ``lr``)."""
        if self.warmup <= 0:
            return self.lr
        return self.lr * min(1.0, self.updates / self.warmup)

    def current_eps(self) -> float:
        """PyTorch's Adam epsilon for the next update: ``eps``, or TensorFlow's ``eps`` in PyTorch's form."""
        if not self.eps_hat:
            return self.eps
        beta2 = self.optimizer.defaults["betas"][1]
        return self.eps / (1.0 - beta2 ** (self.updates + 1)) ** 0.5

    def _get_scaler(self, device: torch.device) -> torch.amp.GradScaler:
        if self.scaler is None:
            self.scaler = torch.amp.GradScaler(device.type)
            if self._scaler_state is not None:
                self.scaler.load_state_dict(self._scaler_state)
        return self.scaler

    def step(self, loss: torch.Tensor) -> dict[str, torch.Tensor]:
        """Backpropagate ``loss`` into this optimiser's parameters and apply one update (no host sync)."""
        loss_finite = torch.isfinite(loss.detach())
        self.optimizer.zero_grad(set_to_none=True)
        scaler = self._get_scaler(loss.device) if self.grad_scaling else None
        if scaler is not None:
            scaler.scale(loss).backward()
            scaler.unscale_(self.optimizer)
        else:
            loss.backward()
        if self.clip:
            grad_norm = nn.utils.clip_grad_norm_(self.params, self.clip, foreach=True)
        else:
            grads = [p.grad for p in self.params if p.grad is not None]
            grad_norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))
        applied = loss_finite & torch.isfinite(grad_norm)
        if self.weight_decay and self.decay_params:  # before the Adam step, as the authors' code applies it
            with torch.no_grad():
                keep = 1.0 - self.weight_decay * applied.to(self.decay_params[0].dtype)
                torch._foreach_mul_(self.decay_params, keep)
        lr, eps = self.current_lr(), self.current_eps()
        for group in self.optimizer.param_groups:
            group["lr"], group["eps"] = lr, eps
        if scaler is not None:
            scaler.step(self.optimizer)  # skips on overflow, on the device (fused Adam)
            scaler.update()
        elif self.check_finite and self.optimizer.defaults.get("fused"):
            self.optimizer.found_inf = (~applied).float()
            try:
                self.optimizer.step()
            finally:
                del self.optimizer.found_inf
        else:
            self.optimizer.step()
        self.updates += 1
        if self.check_finite:
            # With a scaler, overflowing gradients are routine (the scale adapts): only the loss counts.
            finite = loss_finite if scaler is not None else applied
            self.pending.append(_Pending(next(_sequence), self.updates, finite, loss.detach(), loss_finite))
            if len(self.pending) >= self.max_pending:
                self.raise_if_not_finite()
        return {f"{self.name}_grad_norm": grad_norm.detach(), f"{self.name}_lr": torch.tensor(lr)}

    def raise_if_not_finite(self) -> None:
        """Raise :class:`NonFiniteLossError` if an update since the last check was non-finite."""
        raise_if_not_finite([self])

    def zero_grad(self) -> None:
        """Drop the gradients of this optimiser's parameters."""
        self.optimizer.zero_grad(set_to_none=True)

    def state_dict(self) -> dict:
        """Adam's state, the update counter (which drives the warm-up) and the gradient scaler's state."""
        state = {"adam": self.optimizer.state_dict(), "updates": self.updates}
        if self.scaler is not None:
            state["scaler"] = self.scaler.state_dict()
        return state

    def load_state_dict(self, state: dict, strict: bool = True) -> None:
        """Restore what :meth:`state_dict` returned (``strict`` is accepted for SB3's ``set_parameters``)."""
        self.optimizer.load_state_dict(state["adam"])
        self.updates = int(state["updates"])
        self._scaler_state = state.get("scaler")
        if self.scaler is not None and self._scaler_state is not None:
            self.scaler.load_state_dict(self._scaler_state)


def raise_if_not_finite(optimizers: Iterable[ModuleOptimizer]) -> None:
    """Read every pending finite flag of ``optimizers`` (one device-to-host transfer) and clear them.

    Raises :class:`NonFiniteLossError` naming the earliest non-finite update; that update, and any later
    non-finite one, was skipped on the device, so the parameters never saw a NaN.
    """
    records = [(opt, record) for opt in optimizers for record in opt.pending]
    for opt in optimizers:
        opt.pending = []
    if not records:
        return
    flags = torch.stack([record.finite for _, record in records]).cpu()
    if bool(flags.all()):
        return
    opt, record = min(
        (pair for pair, finite in zip(records, flags.tolist()) if not finite), key=lambda pair: pair[1].sequence
    )
    value = record.loss.float().item()
    what = f"loss is {value}" if not bool(record.loss_finite) else f"loss is {value} but its gradients are not finite,"
    raise NonFiniteLossError(
        f"The {opt.name} {what} at {opt.name} update {record.update}: training stopped, and that update was "
        "skipped (the parameters are unchanged by it). Lower the learning rate, check the rewards for "
        "NaN/inf, or disable mixed precision."
    )


def _fused_supported(params: list[torch.Tensor]) -> bool:
    return all(p.is_floating_point() and p.device.type in ("cpu", "cuda") for p in params)
