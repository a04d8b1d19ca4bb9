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
from .._backend import NADBlockBackend
from .._dispatch import Dispatcher, plain_eager
from .._opdef import OpDef
from .._autocast import compute_dtype_of
from ..proj_residual_mlp.reference import residual_dtype
from . import triton, triton_tma
from .backends import SplitBackend, TorchBackend
from .reference import BlockConfig, NADBlockWeights

# In order of preference for backend=None: triton-tma where triton would run, inside
# surge_ops.device_time_only() (outside it its host time refuses it: na2d.triton_tma.HOST_TIME).
dispatcher: Dispatcher[NADBlockBackend] = Dispatcher("nad_block")
for _backend in (triton_tma.BACKEND, triton.BACKEND, SplitBackend(), TorchBackend()):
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
    tensors = (x, *weights)
    if plain_eager(*tensors):
        return OP.eager(chosen, tensors, (cfg,))
    return nad_block_forward(*tensors, *OP.params_of(cfg), chosen.name)


def block_fake(*args):
    """out: x's shape, in the residual stream's dtype."""
    named = OP.arguments(*args)
    x = named["x"]
    return x.new_empty(x.shape, dtype=residual_dtype(x, named["compute_dtype"]))


def block_config(heads, kernel_size, dilation, eps, rope, scale, compute_dtype) -> tuple[BlockConfig]:
    nb = _checks.Neighborhood(tuple(kernel_size), tuple(dilation), (False, False))
    return (BlockConfig(heads, nb, eps, rope, scale, compute_dtype),)


def block_params(cfg: BlockConfig) -> tuple:
    return (cfg.heads, list(cfg.nb.kernel_size), list(cfg.nb.dilation), cfg.eps, cfg.rope, cfg.scale,
            cfg.compute_dtype)


# Backends: forward(x, weights, cfg) -> out and backward(grad_out, x, weights, cfg) -> (d x, d weights...).
OP = OpDef(
    "surge_ops::nad_block",
    tensors=("x", NADBlockWeights),
    params={"heads": int, "kernel_size": list[int], "dilation": list[int], "eps": float, "rope": bool,
            "scale": float, "compute_dtype": torch.dtype},
    outputs=("out",),
    fake=block_fake,
    backend=dispatcher,
    config=block_config,
    params_of=block_params,
    backward_takes_outputs=False,
)
nad_block_forward, nad_block_backward, EagerNADBlock = OP.forward_op, OP.backward_op, OP.eager_function
