"""``surge_ops.proj_residual_mlp``: the NAD block after its attention core, in one op.

At the NAD's large stages (64-256 channels over 128^2-512^2 tokens) the block's token-wise Linear
layers and residual adds are bound by memory traffic, not arithmetic: eager torch writes and re-reads
the 4C-wide MLP hidden twice and every residual sum once. Fused, a token's ``attn`` and ``x`` are
read once and ``out`` written once (docs/performance.md has the arithmetic).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .. import _checks
from .._validation import InvalidValue
from .._autocast import compute_dtype_of
from .._backend import BlockTailBackend
from .._dispatch import Dispatcher, plain_eager
from .._opdef import OpDef
from . import triton
from .backends import TorchBackend
from .reference import BlockTailWeights, residual_dtype

# In order of preference for backend=None (no CUDA kernel: cuBLAS runs the wide stages).
dispatcher: Dispatcher[BlockTailBackend] = Dispatcher("proj_residual_mlp")
for _backend in (triton.BACKEND, TorchBackend()):
    dispatcher.register(_backend)


def check_inputs(attn: Tensor, x: Tensor, weights: BlockTailWeights) -> None:
    _checks.floating(attn, "attn")
    _checks.floating(x, "x")
    if attn.shape != x.shape or x.dim() < 2:
        raise InvalidValue("attn and x", "must have one shape [..., C]", shown=f"{tuple(attn.shape)} and {tuple(x.shape)}")
    C = x.shape[-1]
    _checks.at_least_one("x", C, "channels C", x.shape)
    for name, w in weights._asdict().items():
        _checks.floating(w, name)
    if weights.fc1_weight.dim() != 2:
        raise InvalidValue("fc1_weight", f"must be [hidden, C = {C}] (2-D)", shown=f"shape {tuple(weights.fc1_weight.shape)}")
    hidden = weights.fc1_weight.shape[0]
    _checks.at_least_one("fc1_weight", hidden, "hidden = fc1_weight.shape[0]", weights.fc1_weight.shape)
    expected = {"proj_weight": (C, C), "proj_bias": (C,), "fc1_weight": (hidden, C), "fc1_bias": (hidden,),
                "fc2_weight": (C, hidden), "fc2_bias": (C,)}
    for name, w in weights._asdict().items():
        if tuple(w.shape) != expected[name]:
            raise InvalidValue(name, f"must have shape {expected[name]} (C = {C}, hidden = fc1_weight.shape[0])",
                               shown=f"{tuple(w.shape)}")
        if w.device != x.device:
            raise InvalidValue(name, f"must be on x's device {x.device}", shown=f"{w.device}")
    if attn.device != x.device:
        raise InvalidValue("attn", f"must be on x's device {x.device}", shown=f"{attn.device}")


def proj_residual_mlp(
    attn: Tensor,
    x: Tensor,
    proj_weight: Tensor,
    proj_bias: Tensor,
    fc1_weight: Tensor,
    fc1_bias: Tensor,
    fc2_weight: Tensor,
    fc2_bias: Tensor,
    *,
    backend: str | None = None,
) -> Tensor:
    """``y = x + proj(attn)``, then ``y + fc2(relu(fc1(y)))``: a NAD block after its attention core.

    ``attn`` is the attention core's ``[..., C]`` output (before ``proj``), ``x`` the block's input;
    the weights are ``nn.Linear``'s (``[out, in]``, with biases): proj ``C -> C``, fc1 ``C -> hidden``,
    fc2 ``hidden -> C``. Numerically the eager module chain: Linear operands in the autocast dtype
    inside an autocast region (else attn's dtype), each residual sum in ``promote(x.dtype, that)``.
    Differentiable in every input. ``backend``: ``"triton"``, ``"torch"`` or ``None``.
    """
    weights = BlockTailWeights(proj_weight, proj_bias, fc1_weight, fc1_bias, fc2_weight, fc2_bias)
    check_inputs(attn, x, weights)
    compute_dtype = compute_dtype_of(attn)
    chosen = dispatcher.select(backend, attn, x, weights, compute_dtype)
    tensors = (attn, x, *weights)
    if plain_eager(*tensors):
        return OP.eager(chosen, tensors, (compute_dtype,))
    return proj_residual_mlp_forward(*tensors, compute_dtype, chosen.name)


def tail_fake(attn, x, proj_weight, proj_bias, fc1_weight, fc1_bias, fc2_weight, fc2_bias, compute_dtype):
    """out: x's shape, in the residual stream's dtype."""
    return x.new_empty(x.shape, dtype=residual_dtype(x, compute_dtype))


# Backends: forward(attn, x, weights, compute_dtype) -> out and
# backward(grad_out, attn, x, weights, compute_dtype) -> (d attn, d x, d weights...).
OP = OpDef(
    "surge_ops::proj_residual_mlp",
    tensors=("attn", "x", BlockTailWeights),
    params={"compute_dtype": torch.dtype},
    outputs=("out",),
    fake=tail_fake,
    backend=dispatcher,
    config=lambda compute_dtype: (compute_dtype,),
    params_of=lambda compute_dtype: (compute_dtype,),
    backward_takes_outputs=False,
)
proj_residual_mlp_forward, proj_residual_mlp_backward = OP.forward_op, OP.backward_op
EagerProjResidualMlp = OP.eager_function
