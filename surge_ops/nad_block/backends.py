"""The ``split`` and ``torch`` backends of ``nad_block``, and the backward every backend shares.

Every backend (``surge_ops._backend.NADBlockBackend``) has ``unavailable()``, ``unsupported(x, weights, cfg)``,
``forward(x, weights, cfg) -> out`` and ``backward(grad_out, x, weights, cfg) -> (d x, d weights...)``.

``split`` runs the block as the ops it is made of: the qkv Linear (cuBLAS on a GPU), then
``na2d_qknorm_rope``'s and ``proj_residual_mlp``'s own fastest backends. It is what runs where one
kernel for the whole block does not pay (the GEMM-bound wide stages), and its backward is every
backend's: it recomputes the block from x through those backends' forwards, then runs their fused
backward kernels and the qkv Linear's two matmuls. The backward calls the backends directly, not
autograd, so that it can run inside the op's custom backward under ``torch.compile``.
"""

from __future__ import annotations

import torch

from .._backend import Backend
from .._reductions import column_sums, mm_into
from ..proj_residual_mlp.op import dispatcher as tail_dispatcher
from ..proj_residual_mlp.reference import residual_dtype
from ..qknorm_rope.op import dispatcher as core_dispatcher
from .reference import nad_block_reference, qkv_linear


class Split:
    """The block through the backends of its two fused ops (``None``: each op's automatic choice)."""

    def __init__(self, core: str | None = None, tail: str | None = None):
        self.core, self.tail = core, tail

    def attention(self, x, weights, cfg, x_c=None, for_backward=False):
        """The block up to its tail: (qkv, the core's output and lse, the core's backend, the tail's
        backend, what the core kept for its backward), what the backward differentiates the two ops
        with. ``x_c``: x already in the compute dtype, when the caller has it; ``for_backward``: the
        core's backward follows (a core backend with a ``rerun`` keeps what that backward would
        recompute)."""
        core_args = (weights.norm_params, cfg.heads, cfg.nb, cfg.eps, cfg.rope, cfg.scale)
        with torch.autocast(x.device.type, enabled=False), torch.no_grad():
            qkv = qkv_linear(x if x_c is None else x_c, weights, cfg.compute_dtype)
            core = core_dispatcher.select(self.core, qkv, *core_args)
            rerun = getattr(core, "rerun", None) if for_backward else None
            attn, lse, saved = rerun(qkv, *core_args) if rerun is not None else (*core.forward(qkv, *core_args), None)
            tail = tail_dispatcher.select(self.tail, attn, x, weights.tail, cfg.compute_dtype)
        return qkv, attn, lse, core, tail, saved

    def forward(self, x, weights, cfg):
        _, attn, _, _, tail, _ = self.attention(x, weights, cfg)
        with torch.autocast(x.device.type, enabled=False), torch.no_grad():
            return tail.forward(attn, x, weights.tail, cfg.compute_dtype)

    def backward(self, grad_out, x, weights, cfg):
        if x.numel() == 0:
            return [torch.zeros_like(t) for t in (x, *weights)]
        cd = cfg.compute_dtype
        qkv_weight = weights.qkv_weight
        with torch.no_grad():  # cast once: the rerun's qkv Linear and its backward both read them
            weights = weights._replace(qkv_weight=qkv_weight.to(cd))
            x_c = x.to(cd)
        # the tail's backward recomputes its own forward from (attn, x): only the attention is rerun here
        qkv, attn, lse, core, tail, saved = self.attention(x, weights, cfg, x_c, for_backward=True)
        with torch.autocast(x.device.type, enabled=False), torch.no_grad():
            d_attn, d_x, *d_tail = tail.backward(grad_out, attn, x, weights.tail, cd)
            core_args = (qkv, weights.norm_params, attn, lse, cfg.heads, cfg.nb, cfg.eps, cfg.rope, cfg.scale)
            kept = {} if saved is None else {"saved": saved}
            d_qkv, *d_norm = core.backward(d_attn.contiguous(), *core_args, **kept)
            # the qkv Linear, as autograd differentiates F.linear on operands cast to cd; the products
            # land in their gradients' dtypes straight from the GEMM where it can (_reductions.mm_into)
            d_qkv = d_qkv.reshape(-1, d_qkv.shape[-1]).to(cd)
            d_x = d_x + mm_into(d_qkv, weights.qkv_weight, d_x.dtype).reshape(x.shape)
            d_qkv_weight = mm_into(d_qkv.T, x_c.reshape(-1, x.shape[-1]), qkv_weight.dtype)
            d_qkv_bias = column_sums(d_qkv, torch.promote_types(cd, torch.float32))
        grads = (d_x, d_qkv_weight, d_qkv_bias, *d_norm, *d_tail)
        return [g.to(t.dtype) for g, t in zip(grads, (x, qkv_weight, *weights[1:]))]


class SplitBackend(Backend):
    name = "split"

    def __init__(self, split: Split | None = None):
        self.split = split or Split()

    def forward(self, x, weights, cfg):
        if x.numel() == 0:
            return x.new_empty(x.shape, dtype=residual_dtype(x, cfg.compute_dtype))
        return self._forward(x, weights, cfg)

    def _forward(self, x, weights, cfg):
        return self.split.forward(x, weights, cfg)

    def backward(self, grad_out, x, weights, cfg):
        return self.split.backward(grad_out, x, weights, cfg)


class TorchBackend(SplitBackend):
    """The reference forward; the backward through the two fused ops' reference backwards."""

    name = "torch"

    def __init__(self):
        super().__init__(Split(core="torch", tail="torch"))

    def _forward(self, x, weights, cfg):
        with torch.no_grad():
            return nad_block_reference(x, weights, cfg)
