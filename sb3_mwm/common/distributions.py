"""Distributions of the DreamerV2 family: straight-through categoricals, truncated normal, symlog."""

from __future__ import annotations

import math

import torch


def symlog(x: torch.Tensor) -> torch.Tensor:
    """``sign(x) * log(1 + |x|)``."""
    return torch.sign(x) * torch.log1p(torch.abs(x))


def symexp(x: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`symlog`."""
    return torch.sign(x) * torch.expm1(torch.abs(x))


def sample_one_hot_straight_through(logits: torch.Tensor) -> torch.Tensor:
    """One-hot sample of ``(..., S, K)`` logits with straight-through gradients (sample + p - sg(p))."""
    probs = torch.softmax(logits, -1)
    classes = probs.shape[-1]
    # Inverse-CDF sampling, one uniform per variable: the same distribution as torch.multinomial, which
    # draws one exponential per class and was 16x slower on (80 000, 32) probabilities.
    uniform = torch.rand((*probs.shape[:-1], 1), device=probs.device, dtype=torch.float32)
    index = (probs.detach().float().cumsum(-1) < uniform).sum(-1).clamp_(max=classes - 1)
    return _one_hot(index, probs) + probs - probs.detach()


def _one_hot(index: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``F.one_hot(index)`` in ``like``'s dtype, written there directly (no int64 one-hot and cast: 2-4x faster)."""
    return torch.zeros_like(like).scatter_(-1, index.unsqueeze(-1), 1.0)


def one_hot_mode(logits: torch.Tensor) -> torch.Tensor:
    """The most likely class of each variable, one-hot, with straight-through gradients."""
    probs = torch.softmax(logits, -1)
    return _one_hot(logits.argmax(-1), probs) + probs - probs.detach()


def categorical_kl(logits_p: torch.Tensor, logits_q: torch.Tensor) -> torch.Tensor:
    """KL(p || q) of ``(..., S, K)`` categoricals, summed over the ``S`` variables -> ``(...)``."""
    log_p = torch.log_softmax(logits_p, -1)
    log_q = torch.log_softmax(logits_q, -1)
    return (log_p.exp() * (log_p - log_q)).sum((-2, -1))


_SQRT2 = math.sqrt(2.0)
_LOG_SQRT_2PI_E = 0.5 * math.log(2 * math.pi * math.e)


def _normal_cdf(x: torch.Tensor) -> torch.Tensor:
    return 0.5 * (1 + torch.erf(x / _SQRT2))


def _normal_pdf(x: torch.Tensor) -> torch.Tensor:
    return torch.exp(-0.5 * x * x) / math.sqrt(2 * math.pi)


class TruncatedNormal:
    """Normal(loc, scale) truncated to ``[low, high]``, with reparameterised samples (inverse CDF).

    ``clip > 0`` moves samples at least ``clip`` inside the bounds with a straight-through gradient
    (danijar/dreamerv2's ``TruncNormalDist``).
    """

    def __init__(self, loc: torch.Tensor, scale: torch.Tensor, low: float = -1.0, high: float = 1.0, clip=0.0):
        self.loc, self.scale, self.low, self.high, self.clip = loc, scale, low, high, clip
        self._alpha = (low - loc) / scale
        self._beta = (high - loc) / scale
        self._cdf_alpha = _normal_cdf(self._alpha)
        self._z = (_normal_cdf(self._beta) - self._cdf_alpha).clamp_min(1e-8)

    def rsample(self) -> torch.Tensor:
        """A differentiable sample in ``[low, high]``."""
        eps = torch.finfo(self.loc.dtype).eps
        uniform = torch.rand_like(self.loc)
        u = (self._cdf_alpha + uniform * self._z).clamp(eps, 1 - eps)
        x = (self.loc + self.scale * _SQRT2 * torch.erfinv(2 * u - 1)).clamp(self.low, self.high)
        if self.clip:
            x = x + (x.clamp(self.low + self.clip, self.high - self.clip) - x).detach()
        return x

    def mode(self) -> torch.Tensor:
        """The most likely value: ``loc`` clipped to the bounds."""
        return self.loc.clamp(self.low, self.high)

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """Log density, summed over the last (action) dimension."""
        z = (x - self.loc) / self.scale
        log_pdf = -0.5 * z * z - 0.5 * math.log(2 * math.pi) - torch.log(self.scale) - torch.log(self._z)
        return log_pdf.sum(-1)

    def entropy(self) -> torch.Tensor:
        """Differential entropy, summed over the last (action) dimension."""
        a, b = self._alpha, self._beta
        ent = _LOG_SQRT_2PI_E + torch.log(self.scale * self._z)
        ent = ent + (a * _normal_pdf(a) - b * _normal_pdf(b)) / (2 * self._z)
        return ent.sum(-1)
