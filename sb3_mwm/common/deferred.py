"""Dense layers applied at every step of a loop, with one weight-gradient product for all steps.

A recurrent loop (the RSSM filtering a (B, T) batch) applies the same ``nn.Linear`` to B rows at each
of T steps. Plain autograd then computes T small weight-gradient products (B rows each) and adds them
one by one into the gradient buffer: for the RSSM's GRU, 50 products of 50 rows and 49 additions of a
3 072 x 2 048 matrix per update. :class:`StepwiseLinear` computes the same layer, passes the input
gradient back at each step as usual, and keeps each step's (input, output gradient) pair; after the
last step's backward it forms the weight (and bias) gradient as one product over all B*T rows.

The result is the same gradient (summed in a different order; under autocast it is more accurate,
since the sum over steps is accumulated inside one GEMM instead of in half precision). It also casts
the weight once per loop under autocast, even where the weight does not require grad (autocast caches
the casts of trainable leaves only, so a frozen world model in imagination is cast at every step).
"""

from __future__ import annotations

import torch
from torch import nn

from sb3_mwm.common.layers import autocast_dtype, linear


class _Pairs:
    """Each step's (input, output gradient), appended during backward; no reference to the graph."""

    def __init__(self):
        self.inputs: list[torch.Tensor] = []
        self.grads: list[torch.Tensor] = []


class _Anchor(torch.autograd.Function):
    """Connects the layer's parameters to the steps: its backward runs once every step's has."""

    @staticmethod
    def forward(ctx, pairs: _Pairs, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        ctx.pairs = pairs
        ctx.has_bias = bias is not None
        ctx.param_dtype = weight.dtype
        return weight.new_zeros(())

    @staticmethod
    def backward(ctx, _token_grad):
        pairs = ctx.pairs
        if not pairs.grads:  # no step reached the loss
            return None, None, None
        x = torch.cat(pairs.inputs).flatten(0, -2)
        grad = torch.cat(pairs.grads).flatten(0, -2)
        pairs.inputs.clear()
        pairs.grads.clear()
        grad_weight = (grad.t() @ x).to(ctx.param_dtype)
        grad_bias = grad.sum(0, dtype=torch.float32).to(ctx.param_dtype) if ctx.has_bias else None
        return None, grad_weight, grad_bias


class _Step(torch.autograd.Function):
    """One step's ``x W^T + b``: the input gradient now, the weight gradient left to the anchor."""

    @staticmethod
    def forward(ctx, x, token, pairs, weight, bias):
        ctx.save_for_backward(x, weight)
        ctx.pairs, ctx.token_dtype = pairs, token.dtype
        return linear(x, weight, bias)

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        grad = grad.contiguous()
        ctx.pairs.inputs.append(x)
        ctx.pairs.grads.append(grad)
        grad_x = grad @ weight if ctx.needs_input_grad[0] else None
        return grad_x, torch.zeros((), dtype=ctx.token_dtype, device=grad.device), None, None, None


class StepwiseLinear:
    """``layer`` for the duration of one loop (build it before the loop, call it at each step).

    Outside autograd (no grad, or frozen parameters) each call is a plain ``F.linear`` with the
    weight cast once. The weight may not change while the loop's graph is alive.

    :param layer: the dense layer.
    :param device_type: where it runs (for the autocast dtype).
    """

    def __init__(self, layer: nn.Linear, device_type: str):
        dtype = autocast_dtype(device_type) or layer.weight.dtype
        self.dtype = dtype
        self.weight = layer.weight.detach().to(dtype)
        self.bias = None if layer.bias is None else layer.bias.detach().to(dtype)
        trainable = layer.weight.requires_grad or (layer.bias is not None and layer.bias.requires_grad)
        self.pairs = _Pairs()
        tracked = trainable and torch.is_grad_enabled()
        self.token = _Anchor.apply(self.pairs, layer.weight, layer.bias) if tracked else None

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        x = x.to(self.dtype)
        if self.token is None:
            return linear(x, self.weight, self.bias)
        return _Step.apply(x, self.token, self.pairs, self.weight, self.bias)
