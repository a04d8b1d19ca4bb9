"""``surge_ops.nad_block``: one whole NAD block (qkv Linear, QK-LayerNorm, 2-D RoPE, neighborhood
attention, proj, residual, ReLU MLP, residual) as one op.

The backward recomputes the block from its input: a training step keeps only ``x`` (and the
weights) per block, and the backward rebuilds the rest through the fused attention core's and block
tail's backends, whose backward kernels then differentiate it (``backends.Split``).
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from .. import _checks
from .. import _validation as check
from .._validation import InvalidType, InvalidValue
from .._dispatch import Dispatcher, kernel_backends, plain_eager, records_grad
from ..proj_residual_mlp.op import compute_dtype_of
from ..proj_residual_mlp.reference import residual_dtype
from .backends import SplitBackend, TorchBackend
from .reference import BlockConfig, NADBlockWeights

dispatcher = Dispatcher("nad_block")
for _backend in (*kernel_backends(__package__, ("triton", "triton_tma")), SplitBackend(), TorchBackend()):
    dispatcher.register(_backend)


def expected_shapes(C: int, hidden: int, head_dim: int) -> dict[str, tuple[int, ...]]:
    return {
        "qkv_weight": (3 * C, C), "qkv_bias": (3 * C,),
        "q_norm_weight": (head_dim,), "q_norm_bias": (head_dim,), "k_norm_weight": (head_dim,), "k_norm_bias": (head_dim,),
        "proj_weight": (C, C), "proj_bias": (C,), "fc1_weight": (hidden, C), "fc1_bias": (hidden,),
        "fc2_weight": (C, hidden), "fc2_bias": (C,),
    }


def as_weights(weights) -> NADBlockWeights:
    if isinstance(weights, NADBlockWeights):
        return weights
    if not isinstance(weights, Sequence) or len(weights) != len(NADBlockWeights._fields):
        raise InvalidType("weights", f"must be a NADBlockWeights (or a sequence of its {len(NADBlockWeights._fields)} "
                          f"tensors: {', '.join(NADBlockWeights._fields)})", weights, shown=type(weights).__name__)
    return NADBlockWeights(*weights)


def check_inputs(x: Tensor, weights: NADBlockWeights, heads, rope: bool) -> int:
    """Checks the block input, the parameters and ``heads``; returns the head dim."""
    _checks.floating(x, "x")
    if x.dim() != 4:
        raise InvalidValue("x", "must be [batch, X, Y, C] (4-D, channels last)", x, shown=f"shape {tuple(x.shape)}")
    heads = check.integer_at_least("heads", heads, 1)
    C = x.shape[-1]
    if C % heads:
        raise InvalidValue("x", f"must have a width C divisible by heads = {heads}", x, shown=f"C = {C}")
    head_dim = C // heads
    _checks.at_least_one("x", head_dim, "head_dim = C / heads", x.shape)
    if rope and head_dim % 4:
        raise InvalidValue("x", "must have a head_dim = C / heads divisible by 4 for 2-D RoPE (or pass rope=False)", x,
                           shown=f"head_dim {head_dim}")
    for name, w in weights._asdict().items():
        _checks.floating(w, name)
    if weights.fc1_weight.dim() != 2:
        raise InvalidValue("fc1_weight", f"must be [hidden, C = {C}] (2-D)", weights.fc1_weight,
                           shown=f"shape {tuple(weights.fc1_weight.shape)}")
    for name, shape in expected_shapes(C, weights.fc1_weight.shape[0], head_dim).items():
        w = getattr(weights, name)
        if tuple(w.shape) != shape:
            raise InvalidValue(name, f"must have shape {shape} (C = {C}, heads = {heads}, hidden = fc1_weight.shape[0])",
                               w, shown=f"shape {tuple(w.shape)}")
        if w.device != x.device:
            raise InvalidValue(name, f"must be on x's device {x.device}", w, shown=f"{w.device}")
    return head_dim


def nad_block(
    x: Tensor,
    weights: NADBlockWeights | Sequence[Tensor],
    *,
    heads: int,
    kernel_size: int | Sequence[int] = 9,
    dilation: int | Sequence[int] = 1,
    eps: float = 1e-6,
    rope: bool = True,
    scale: float | None = None,
    backend: str | None = None,
) -> Tensor:
    """A NAD block: ``y = x + proj(attn(x))``, then ``y + fc2(relu(fc1(y)))``, on ``x [B, X, Y, C]``.

    ``attn`` is the released block's attention: the qkv Linear, LayerNorm of q and k per head over
    ``D = C / heads`` (``eps``), axial 2-D RoPE (``rope``) and neighborhood attention with
    ``kernel_size`` / ``dilation`` (:func:`surge_ops.na2d_qknorm_rope`). ``weights`` holds the
    block's parameters (:class:`NADBlockWeights`, ``nn.Linear`` / ``nn.LayerNorm`` layouts). Numerically
    the eager module chain: Linear operands in the autocast dtype inside an autocast region (else x's),
    residual sums in ``promote(x.dtype, that)``. Differentiable in x and every weight; the backward
    recomputes the block from x. ``backend``: ``"triton"`` (one kernel), ``"split"`` (the ops it is made
    of), ``"torch"`` (reference) or ``None``.
    """
    weights = as_weights(weights)
    rope = check.boolean("rope", rope)
    head_dim = check_inputs(x, weights, heads, rope)
    eps = check.positive("eps", eps)
    nb = _checks.neighborhood(kernel_size, dilation, False, x.shape[1:3])
    scale = _checks.resolve_scale(scale, head_dim)
    cfg = BlockConfig(heads, nb, float(eps), rope, scale, compute_dtype_of(x))
    chosen = dispatcher.select(backend, x, weights, cfg)
    if plain_eager(x, *weights):
        if records_grad(x, *weights):
            return EagerNADBlock.apply(x, chosen, cfg, *weights)
        return chosen.forward(x, weights, cfg)
    return nad_block_forward(x, *weights, heads, list(nb.kernel_size), list(nb.dilation), cfg.eps, rope, scale,
                             cfg.compute_dtype, chosen.name)


def _config(heads, kernel_size, dilation, eps, rope, scale, compute_dtype) -> BlockConfig:
    nb = _checks.Neighborhood(tuple(kernel_size), tuple(dilation), (False, False))
    return BlockConfig(heads, nb, eps, rope, scale, compute_dtype)


@torch.library.custom_op("surge_ops::nad_block_forward", mutates_args=())
def nad_block_forward(
    x: Tensor, qkv_weight: Tensor, qkv_bias: Tensor, q_norm_weight: Tensor, q_norm_bias: Tensor,
    k_norm_weight: Tensor, k_norm_bias: Tensor, proj_weight: Tensor, proj_bias: Tensor, fc1_weight: Tensor,
    fc1_bias: Tensor, fc2_weight: Tensor, fc2_bias: Tensor, heads: int, kernel_size: list[int], dilation: list[int],
    eps: float, rope: bool, scale: float, compute_dtype: torch.dtype, backend: str,
) -> Tensor:
    weights = NADBlockWeights(qkv_weight, qkv_bias, q_norm_weight, q_norm_bias, k_norm_weight, k_norm_bias,
                              proj_weight, proj_bias, fc1_weight, fc1_bias, fc2_weight, fc2_bias)
    cfg = _config(heads, kernel_size, dilation, eps, rope, scale, compute_dtype)
    return dispatcher.get(backend).forward(x, weights, cfg)


@nad_block_forward.register_fake
def _(x, *args):
    compute_dtype = args[-2]
    return x.new_empty(x.shape, dtype=residual_dtype(x, compute_dtype))


@torch.library.custom_op("surge_ops::nad_block_backward", mutates_args=())
def nad_block_backward(
    grad_out: Tensor, x: Tensor, qkv_weight: Tensor, qkv_bias: Tensor, q_norm_weight: Tensor, q_norm_bias: Tensor,
    k_norm_weight: Tensor, k_norm_bias: Tensor, proj_weight: Tensor, proj_bias: Tensor, fc1_weight: Tensor,
    fc1_bias: Tensor, fc2_weight: Tensor, fc2_bias: Tensor, heads: int, kernel_size: list[int], dilation: list[int],
    eps: float, rope: bool, scale: float, compute_dtype: torch.dtype, backend: str,
) -> list[Tensor]:
    tensors = (x, qkv_weight, qkv_bias, q_norm_weight, q_norm_bias, k_norm_weight, k_norm_bias, proj_weight,
               proj_bias, fc1_weight, fc1_bias, fc2_weight, fc2_bias)
    cfg = _config(heads, kernel_size, dilation, eps, rope, scale, compute_dtype)
    return dispatcher.get(backend).backward(grad_out, x, NADBlockWeights(*tensors[1:]), cfg)


@nad_block_backward.register_fake
def _(grad_out, *args):
    return [torch.empty_like(t) for t in args[:13]]


def _setup_context(ctx, inputs, output):
    ctx.save_for_backward(*inputs[:13])
    ctx.args = inputs[13:]


def _backward(ctx, grad_out):
    grads = nad_block_backward(grad_out.contiguous(), *ctx.saved_tensors, *ctx.args)
    return (*grads, *([None] * len(ctx.args)))


nad_block_forward.register_autograd(_backward, setup_context=_setup_context)


class EagerNADBlock(torch.autograd.Function):
    """The custom op's autograd, straight onto the backend: for plain eager calls (see plain_eager)."""

    @staticmethod
    def forward(ctx, x, backend, cfg, *weights):
        ctx.save_for_backward(x, *weights)
        ctx.args = (backend, cfg)
        return backend.forward(x, NADBlockWeights(*weights), cfg)

    @staticmethod
    def backward(ctx, grad_out):
        x, *weights = ctx.saved_tensors
        backend, cfg = ctx.args
        d_x, *d_weights = backend.backward(grad_out.contiguous(), x, NADBlockWeights(*weights), cfg)
        return (d_x, None, None, *d_weights)
