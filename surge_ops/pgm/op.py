"""``surge_ops.pgm_loss``: the public signature, its checks, the custom op and its autograd.

The kernels compute the loss and its gradient w.r.t. ``pred`` in one pass (``surge_ops::pgm_forward``);
the backward pass only scales that saved gradient by the incoming one, so no backward kernel exists.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .. import _checks
from .. import _validation as check
from .._validation import InvalidType, InvalidValue
from .._backend import PgmBackend
from .._dispatch import Dispatcher, plain_eager, records_grad
from .._opdef import OpDef
from . import cuda, triton
from .backends import TorchBackend

# In order of preference for backend=None (_dispatch.KERNEL_PREFERENCE).
dispatcher: Dispatcher[PgmBackend] = Dispatcher("pgm")
for _backend in (cuda.BACKEND, triton.BACKEND, TorchBackend()):
    dispatcher.register(_backend)

REDUCTIONS = ("mean", "none")
POINT_DTYPES = (torch.float32, torch.bfloat16, torch.float16, torch.float64)


def check_inputs(pred: Tensor, gt: Tensor, valid: Tensor, edge_mask: Tensor | None, eps, reduction) -> float:
    """Checks every argument; returns ``eps`` as a float."""
    for name, t in (("pred", pred), ("gt", gt)):
        _checks.floating(t, name)
        if t.dim() != 4 or t.shape[-1] != 3:
            raise InvalidValue(name, "must be a point map [batch, H, W, 3]", shown=f"shape {tuple(t.shape)}")
        if t.dtype not in POINT_DTYPES:
            raise InvalidType(name, "must be float32, bfloat16, float16 or float64", shown=f"{t.dtype}")
    _checks.same_device_dtype({"pred": pred, "gt": gt})
    if gt.shape != pred.shape:
        raise InvalidValue("gt", f"must have pred's shape {tuple(pred.shape)}", shown=f"{tuple(gt.shape)}")
    masks = {"valid": valid} if edge_mask is None else {"valid": valid, "edge_mask": edge_mask}
    for name, m in masks.items():
        if not isinstance(m, Tensor):
            raise InvalidType(name, "must be a torch.Tensor", shown=type(m).__name__)
        if m.dtype != torch.bool:
            raise InvalidType(name, "must be a bool tensor", shown=f"dtype {m.dtype}")
        if m.shape != pred.shape[:3]:
            raise InvalidValue(name, f"must be [batch, H, W] = {tuple(pred.shape[:3])}", shown=f"{tuple(m.shape)}")
        if m.device != pred.device:
            raise InvalidValue(name, f"must be on pred's device {pred.device}", shown=f"{m.device}")
    if torch.is_grad_enabled() and gt.requires_grad:
        raise InvalidValue("gt", "must not require grad: pgm_loss treats gt as a label and gives it no gradient; "
                                 "pass gt.detach()", shown="requires_grad=True")
    check.choice("reduction", reduction, REDUCTIONS)
    return check.positive("eps", eps)


def pgm_loss(
    pred: Tensor,
    gt: Tensor,
    valid: Tensor,
    edge_mask: Tensor | None = None,
    *,
    eps: float = 1e-6,
    reduction: str = "mean",
    backend: str | None = None,
) -> Tensor:
    """The point gradient matching loss of SurGe (paper eq. 3), differentiable w.r.t. ``pred``.

    ``pred``, ``gt``: point maps ``[B, H, W, 3]`` (same dtype; fp32, bf16 and fp16 are computed in
    fp32). ``valid``, ``edge_mask``: bool ``[B, H, W]``. A horizontal or vertical neighbour pair counts
    when both pixels are valid and neither is on an edge; its residual is
    ``||g(pred) - g(gt)||`` with ``g(Q) = (Q_b - Q_a) / max(min(Q_a.z, Q_b.z), eps)``.
    ``reduction="mean"``: per direction, the mean over the batch's counted pairs, then the average of
    the two directions (a 0-d fp32 tensor); ``"none"``: the same per sample (``[B]``). A direction
    with no counted pair contributes 0; no counted pair gives 0 with a zero gradient.

    ``gt`` is a label: it must not require grad. Values at pixels outside every counted pair are
    ignored, NaN included. A NaN/inf point in a counted pair raises ``ValueError`` in the ``torch``
    backend (outside ``torch.compile``); the kernels propagate it into the loss and gradient.
    ``backend``: ``"cuda"``, ``"triton"``, ``"torch"`` or ``None`` (the fastest that supports the call).
    ``eps`` is a finite number > 0. An empty batch gives 0 (``"mean"``) or an empty ``[0]`` (``"none"``).
    """
    eps = check_inputs(pred, gt, valid, edge_mask, eps, reduction)
    if _checks.empty_batch(pred):
        chosen = dispatcher.reference(backend)
    else:
        chosen = dispatcher.select(backend, pred, gt, valid, edge_mask)
    if chosen.delegate is not None:  # the torch reference: autograd differentiates it
        return chosen.delegate(pred, gt, valid, edge_mask, eps, reduction)
    edge = None if edge_mask is None else edge_mask.contiguous()
    tensors = (pred.contiguous(), gt.contiguous(), valid.contiguous(), edge)
    if plain_eager(*(t for t in tensors if t is not None)):
        # compute_grad: the forward computes d loss / d pred only where autograd records (then through
        # the eager Function, which keeps it for the backward)
        per_sample, _ = OP.eager(chosen, tensors, (float(eps), reduction == "none", records_grad(pred)))
    else:
        per_sample, _ = pgm_forward(*tensors, float(eps), reduction == "none", records_grad(pred), chosen.name)
    return per_sample if reduction == "none" else per_sample.sum()


def pgm_fake(pred, gt, valid, edge_mask, eps, per_sample, compute_grad):
    loss = pred.new_empty(pred.shape[:1], dtype=torch.float32)
    return loss, pred.new_empty(pred.shape if compute_grad else (0,))


def scaled_grad(grads, outputs):
    """d loss / d pred: the gradient the forward computed, times the incoming one (per sample)."""
    (grad_loss,), (_, grad) = grads, outputs
    if grad.numel() == 0 and grad_loss.numel() > 0:
        raise RuntimeError("pgm_forward ran with compute_grad=False, so it saved no gradient for pred")
    return ((grad * grad_loss.to(torch.float32).view(-1, 1, 1, 1)).to(grad.dtype),)  # grad is in pred's dtype


# Backends: forward(pred, gt, valid, edge_mask, eps, per_sample, compute_grad) -> (loss [B] fp32, d loss / d pred).
OP = OpDef(
    "surge_ops::pgm",
    tensors=("pred", "gt", "valid", "edge_mask"),
    optional=("edge_mask",),
    grad_inputs=("pred",),
    params={"eps": float, "per_sample": bool, "compute_grad": bool},
    outputs=("loss", "grad"),
    differentiable=("loss",),
    fake=pgm_fake,
    backend=dispatcher,
    config=lambda eps, per_sample, compute_grad: (eps, per_sample, compute_grad),
    params_of=lambda eps, per_sample, compute_grad: (eps, per_sample, compute_grad),
    formula=scaled_grad,
)
pgm_forward, EagerPgm = OP.forward_op, OP.eager_function
