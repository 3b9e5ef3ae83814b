"""Building blocks: TensorFlow-style initialisation, MLPs, ViT blocks, 2-D sin-cos positions."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


def init_dense(layer: nn.Linear) -> nn.Linear:
    """Glorot-uniform weights and zero bias: Keras' default, used by the authors' code."""
    nn.init.xavier_uniform_(layer.weight)
    if layer.bias is not None:
        nn.init.zeros_(layer.bias)
    return layer


def init_output(layer: nn.Linear, scale: float = 0.1) -> nn.Linear:
    """VarianceScaling(scale, fan_avg, uniform): the authors' init of distribution heads (outscale 0.1)."""
    fan_avg = (layer.in_features + layer.out_features) / 2
    limit = math.sqrt(3.0 * scale / fan_avg)
    nn.init.uniform_(layer.weight, -limit, limit)
    if layer.bias is not None:
        nn.init.zeros_(layer.bias)
    return layer


class MLP(nn.Module):
    """``layers`` dense ELU layers of ``units``, then a linear output initialised at scale 0.1.

    The distribution heads' network (actor, critic, reward, discount): its output is fp32 under
    autocast too, so every distribution and loss is formed in fp32 (the authors' ``DistLayer`` casts).
    """

    def __init__(self, in_dim: int, out_dim: int, units: int, layers: int, out_scale: float = 0.1):
        super().__init__()
        hidden: list[nn.Module] = []
        for i in range(layers):
            hidden += [init_dense(nn.Linear(in_dim if i == 0 else units, units)), nn.ELU()]
        self.hidden = nn.Sequential(*hidden)
        self.out = init_output(nn.Linear(units if layers else in_dim, out_dim), out_scale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.hidden(x)).float()


CPU_FUSED_TRAINING = True
"""Whether CPU half-precision training takes the fused paths (:func:`dense`, :class:`_CPUHalfAttention`)."""


def dense(layer: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    """``layer(x)``, through :func:`linear` under CPU bf16 autocast (casting as autocast would)."""
    if CPU_FUSED_TRAINING and x.device.type == "cpu" and autocast_dtype("cpu") == torch.bfloat16:
        dtype = torch.bfloat16
        bias = None if layer.bias is None else layer.bias.to(dtype)
        return linear(x.to(dtype), layer.weight.to(dtype), bias)
    return layer(x)


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``F.linear(x, weight, bias)``; on CPU in bf16 the bias is added inside oneDNN's product.

    ``F.linear`` with a bias first writes the broadcast bias into the output, then accumulates the
    product onto it: one more pass over the output (a third of a bf16 layer's forward time at
    165 000 x 128 -> 512 on the development CPU). The gradients are the ones autograd forms for it.
    """
    if not (
        CPU_FUSED_TRAINING
        and bias is not None
        and x.device.type == "cpu"
        and x.dtype == weight.dtype == bias.dtype == torch.bfloat16
        and not torch.compiler.is_compiling()
        and _onednn_linear_works(torch.bfloat16)
    ):
        return F.linear(x, weight, bias)
    if torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad or bias.requires_grad):
        return _BiasLinear.apply(x, weight, bias)
    return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "none", [], "")


class _BiasLinear(torch.autograd.Function):
    """``x W^T + b`` on oneDNN with the bias fused into the product; autograd's gradients, bit for bit."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x, weight)
        return torch.ops.mkldnn._linear_pointwise(x, weight, bias, "none", [], "")

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        with torch.autocast("cpu", enabled=False):
            grad = grad.to(weight.dtype)
            rows = grad.reshape(-1, grad.shape[-1])
            grad_x = (rows @ weight).view(x.shape) if ctx.needs_input_grad[0] else None
            # grad^T x, as autograd's addmm backward forms it for a transposed weight ((x^T grad)^T sums
            # in another order)
            grad_weight = rows.t() @ x.reshape(-1, x.shape[-1]) if ctx.needs_input_grad[1] else None
            grad_bias = rows.sum(0) if ctx.needs_input_grad[2] else None
        return grad_x, grad_weight, grad_bias


class Attention(nn.Module):
    """Multi-head self-attention on ``scaled_dot_product_attention`` (fused kernels where available)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"width {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.qkv = init_dense(nn.Linear(dim, 3 * dim))
        self.proj = init_dense(nn.Linear(dim, dim))

    def split_heads(self, qkv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, N, 3D) projections -> q, k, v as (B, heads, N, D/heads) views."""
        batch, tokens, width = qkv.shape
        # unbind, not qkv[0], qkv[1], qkv[2]: its backward is one stack instead of three zero-fill-and-copy.
        return qkv.view(batch, tokens, 3, self.heads, width // (3 * self.heads)).permute(2, 0, 3, 1, 4).unbind(0)

    @staticmethod
    def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """softmax(q k^T / sqrt(d)) v for (B, heads, N, d) inputs, with the kernel that is fastest here."""
        if q.device.type == "cpu" and q.dtype in (torch.bfloat16, torch.float16):
            # On CPU, for these short sequences (17-66 tokens), two batched bf16 products and a softmax
            # are 1.3-1.5x faster than casting q, k, v to fp32 for the fp32 flash kernel, and the bf16
            # flash kernel's backward is 4x slower still (benchmarks/results/throughput.md). The softmax
            # accumulates in fp32; the probabilities are rounded to bf16 for the second product, as
            # flash attention does on GPUs.
            with torch.autocast("cpu", enabled=False):
                # k gathered row by row into (B, heads, N, d), then a transposed view: the product reads
                # it as a transposed operand, where k^T itself would be materialised element by element.
                scores = torch.matmul(q, k.contiguous().transpose(-2, -1)) * q.shape[-1] ** -0.5
                return torch.matmul(torch.softmax(scores, -1), v)
        return F.scaled_dot_product_attention(q, k, v)

    def merge_heads(self, out: torch.Tensor) -> torch.Tensor:
        """(B, heads, N, d) -> (B, N, heads * d)."""
        batch, _, tokens, _ = out.shape
        return out.transpose(1, 2).reshape(batch, tokens, -1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        qkv = dense(self.qkv, x)
        if _cpu_half_attention(qkv):
            return dense(self.proj, _CPUHalfAttention.apply(qkv, self.heads))
        q, k, v = self.split_heads(qkv)  # (B, heads, N, D/heads) each
        return dense(self.proj, self.merge_heads(self.attend(q, k, v)))


def _cpu_half_attention(qkv: torch.Tensor) -> bool:
    """Whether attention on these projections takes :class:`_CPUHalfAttention` (CPU, bf16 / fp16, eager)."""
    return (
        CPU_FUSED_TRAINING
        and qkv.device.type == "cpu"
        and qkv.dtype in (torch.bfloat16, torch.float16)
        and not torch.compiler.is_compiling()
    )


class _CPUHalfAttention(torch.autograd.Function):
    """Multi-head self-attention from the (B, N, 3D) projections to the merged (B, N, D) output.

    What :meth:`Attention.attend` computes on CPU in half precision, with fewer passes over memory:
    1/sqrt(d) is applied inside the score product (``baddbmm``'s alpha, on the fp32 accumulator) and
    inside the backward's dq and dk products, instead of in passes over the N x N scores and their
    gradient; and the backward writes dq, dk and dv straight into the layout of the projections
    (autograd stacks them, then copies the stack into that layout). Where 1/sqrt(d) is a power of two
    (d = 16, 64: the tiny preset, the paper's AE) every value is :meth:`Attention.attend`'s bit for
    bit; otherwise (d = 32) the scores and dq, dk are rounded once instead of twice.
    """

    @staticmethod
    def forward(ctx, qkv: torch.Tensor, heads: int) -> torch.Tensor:
        batch, tokens, width = qkv.shape
        d = width // (3 * heads)
        scale = d**-0.5
        with torch.autocast("cpu", enabled=False):
            split = qkv.view(batch, tokens, 3, heads, d).permute(2, 0, 3, 1, 4)  # (3, B, heads, N, d) view
            q, k, v = (split[i].reshape(batch * heads, tokens, d) for i in range(3))
            scores = q.new_empty(batch * heads, tokens, tokens).baddbmm_(q, k.transpose(1, 2), beta=0, alpha=scale)
            probs = torch.softmax(scores, -1)
            out = torch.bmm(probs, v).view(batch, heads, tokens, d).transpose(1, 2).reshape(batch, tokens, -1)
        ctx.save_for_backward(q, k, v, probs)
        ctx.heads, ctx.scale = heads, scale
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        q, k, v, probs = ctx.saved_tensors
        heads, scale = ctx.heads, ctx.scale
        batch, tokens, width = grad.shape
        d = width // heads
        with torch.autocast("cpu", enabled=False):
            grad = grad.to(v.dtype).view(batch, tokens, heads, d).transpose(1, 2).reshape(batch * heads, tokens, d)
            grad_v = torch.bmm(probs.transpose(1, 2), grad)
            grad_scores = torch._softmax_backward_data(torch.bmm(grad, v.transpose(1, 2)), probs, -1, probs.dtype)
            grad_q = torch.empty_like(q).baddbmm_(grad_scores, k, beta=0, alpha=scale)
            grad_k = torch.empty_like(k).baddbmm_(grad_scores.transpose(1, 2), q, beta=0, alpha=scale)
            grad_qkv = grad.new_empty(batch, tokens, 3, heads, d)
            split = grad_qkv.permute(2, 0, 3, 1, 4)
            for i, part in enumerate((grad_q, grad_k, grad_v)):
                split[i].copy_(part.view(batch, heads, tokens, d))
        return grad_qkv.view(batch, tokens, 3 * width), None


class ViTBlock(nn.Module):
    """Pre-LayerNorm transformer block (tfimm's ViTBlock): attention and GELU MLP, each residual."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(init_dense(nn.Linear(dim, hidden)), nn.GELU(), init_dense(nn.Linear(hidden, dim)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        fc1, gelu, fc2 = self.mlp
        return x + dense(fc2, gelu(dense(fc1, self.norm2(x))))


class ViT(nn.Module):
    """A stack of ``depth`` ViT blocks followed by a final LayerNorm.

    Without gradients on CPU (MWM's feature pass over the world-model batch, acting), the blocks run
    through oneDNN linear layers with the bias, GELU and residual add fused into the products: the
    same function, 9 % (fp32) to 15-18 % (bf16) faster per block, since fewer passes over the
    (tokens x 4D) activations are made. ``fused_inference = False`` turns this off.
    """

    def __init__(self, dim: int, depth: int, heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.blocks = nn.ModuleList(ViTBlock(dim, heads, mlp_ratio) for _ in range(depth))
        self.norm = nn.LayerNorm(dim, eps=1e-6)
        self.fused_inference = True

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if autocast_dtype(x.device.type) == torch.bfloat16 and x.dtype != torch.bfloat16:
            # Under bf16 autocast the residual stream runs in bf16 too (fp32's range; LayerNorm still
            # accumulates in fp32): an fp32 stream makes every block cast its LayerNorm outputs to
            # bf16 for the products, and their gradients back, and doubles the traffic of the residual
            # adds and LayerNorms, all memory-bound (AE update 2.78 -> 2.59 s, world model 5.71 ->
            # 4.92 s at paper size on the development CPU, benchmarks/results/throughput.md).
            x = x.to(torch.bfloat16)
        dtype = self._fused_dtype(x) if self.fused_inference else None
        if dtype is not None:
            with torch.autocast("cpu", enabled=False):
                for block in self.blocks:
                    x = _fused_block(block, x, dtype)
                return self.norm(x)
        for block in self.blocks:
            x = block(x)
        return self.norm(x)

    @staticmethod
    def _fused_dtype(x: torch.Tensor) -> torch.dtype | None:
        """The compute dtype of the fused CPU inference path, or None where it does not apply."""
        if torch.is_grad_enabled() or x.device.type != "cpu" or torch.compiler.is_compiling():
            return None
        dtype = autocast_dtype("cpu") or x.dtype
        return dtype if dtype in (torch.float32, torch.bfloat16) and _onednn_linear_works(dtype) else None


def autocast_dtype(device_type: str) -> torch.dtype | None:
    """The dtype autocast casts to on ``device_type`` now, or ``None`` where autocast is off."""
    try:
        enabled, dtype = torch.is_autocast_enabled(device_type), torch.get_autocast_dtype(device_type)
    except (TypeError, AttributeError):  # torch < 2.4
        if device_type == "cpu":
            enabled, dtype = torch.is_autocast_cpu_enabled(), torch.get_autocast_cpu_dtype()
        else:
            enabled, dtype = torch.is_autocast_enabled(), torch.get_autocast_gpu_dtype()
    return dtype if enabled else None


_ONEDNN_LINEAR: dict[torch.dtype, bool] = {}


def _onednn_linear_works(dtype: torch.dtype) -> bool:
    """Whether oneDNN's fused linear ops (``torch.ops.mkldnn``) run for ``dtype`` on this CPU and torch build."""
    if dtype not in _ONEDNN_LINEAR:
        try:
            x, w, b = torch.ones(2, 4, dtype=dtype), torch.ones(3, 4, dtype=dtype), torch.zeros(3, dtype=dtype)
            gelu = torch.ops.mkldnn._linear_pointwise(x, w, b, "gelu", [], "none")
            added = torch.ops.mkldnn._linear_pointwise.binary(x, torch.ones(2, 3, dtype=dtype), w, b, "add")
            expected = F.gelu(torch.full((2, 3), 4.0))
            _ONEDNN_LINEAR[dtype] = bool(torch.allclose(gelu.float(), expected, rtol=1e-2)) and bool((added == 5).all())
        except (AttributeError, RuntimeError, NotImplementedError):
            _ONEDNN_LINEAR[dtype] = False
    return _ONEDNN_LINEAR[dtype]


def _weights(layer: nn.Linear, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The layer's weight and bias in ``dtype`` (as autocast casts them)."""
    return layer.weight.to(dtype), None if layer.bias is None else layer.bias.to(dtype)


def _linear(
    x: torch.Tensor, layer: nn.Linear, dtype: torch.dtype, attr: str = "none", algorithm: str = ""
) -> torch.Tensor:
    """layer(x) computed in ``dtype`` on oneDNN, ``attr`` (``"gelu"``) applied to the accumulator."""
    return torch.ops.mkldnn._linear_pointwise(x.to(dtype), *_weights(layer, dtype), attr, [], algorithm)


def _linear_add(x: torch.Tensor, layer: nn.Linear, residual: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """residual + layer(x), the addition fused into the product where the dtypes agree."""
    if residual.dtype == dtype:
        weight, bias = _weights(layer, dtype)
        return torch.ops.mkldnn._linear_pointwise.binary(x.to(dtype), residual.contiguous(), weight, bias, "add")
    return residual + _linear(x, layer, dtype)  # bf16 products, an fp32 residual stream (as under autocast)


def _fused_block(block: ViTBlock, x: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """:meth:`ViTBlock.forward` without gradients, on oneDNN's fused linear ops, computing in ``dtype``.

    Mirrors what CPU autocast does in the eager block: LayerNorm in the residual stream's dtype,
    products (and their bias) in ``dtype``, the residual stream keeping its own dtype. The only
    difference under bf16 is that GELU is applied to the product's fp32 accumulator before rounding.
    """
    attn = block.attn
    qkv = _linear(block.norm1(x), attn.qkv, dtype)
    if _cpu_half_attention(qkv):
        heads = _CPUHalfAttention.apply(qkv, attn.heads)
    else:
        heads = attn.merge_heads(attn.attend(*attn.split_heads(qkv)))
    x = _linear_add(heads, attn.proj, x, dtype)
    fc1, gelu, fc2 = block.mlp
    hidden = _linear(block.norm2(x), fc1, dtype, "gelu", gelu.approximate)
    return _linear_add(hidden, fc2, x, dtype)


def _sincos_1d(dim: int, positions: np.ndarray) -> np.ndarray:
    omega = 1.0 / 10000 ** (np.arange(dim // 2, dtype=np.float64) / (dim / 2.0))
    angles = np.einsum("m,d->md", positions.reshape(-1), omega)
    return np.concatenate([np.sin(angles), np.cos(angles)], axis=1)


def sincos_2d(dim: int, grid: int) -> tuple[torch.Tensor, torch.Tensor]:
    """MAE's fixed 2-D sin-cos positions: ``(grid*grid, dim)`` patch positions and the corner position.

    As in the authors' ``mae_utils``, the table is built on a ``(grid+1) x (grid+1)`` lattice: patches
    take the ``grid x grid`` crop and the extra token (reward, or the moved CLS) takes the corner
    ``(grid, grid)``.
    """
    if dim % 4:
        raise ValueError(f"sin-cos positions need a width divisible by 4, got {dim}")
    size = grid + 1
    ys, xs = np.meshgrid(np.arange(size, dtype=np.float64), np.arange(size, dtype=np.float64), indexing="ij")
    table = np.concatenate([_sincos_1d(dim // 2, xs), _sincos_1d(dim // 2, ys)], axis=1).reshape(size, size, dim)
    patches = torch.tensor(table[:grid, :grid].reshape(grid * grid, dim), dtype=torch.float32)
    corner = torch.tensor(table[grid, grid], dtype=torch.float32)
    return patches, corner


def count_parameters(module: nn.Module) -> int:
    """Number of parameters of ``module``."""
    return sum(p.numel() for p in module.parameters())
