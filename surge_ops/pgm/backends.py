"""The ``torch`` (reference) backend of ``pgm_loss``.

A kernel backend (``cuda.py``, ``triton.py``; ``surge_ops._backend.PgmBackend``) has ``unavailable()``,
``unsupported(pred, gt, valid, edge_mask)`` and
``forward(pred, gt, valid, edge_mask, eps, per_sample, compute_grad) -> (loss, grad)``:
``loss`` is fp32 ``[B]``, each sample's share of the loss (their sum is the "mean" loss when
``per_sample`` is false, each is the sample's own loss when it is true); ``grad`` is
d loss[b] / d pred[b] in pred's dtype (an empty tensor when ``compute_grad`` is false). It runs inside
the ``surge_ops::pgm_forward`` custom op; the backward pass only scales ``grad``. This one delegates
(``delegate(pred, gt, valid, edge_mask, eps, reduction)``, no ``forward``).
"""

from __future__ import annotations

from .._backend import Backend
from .reference import pgm_loss_reference


class TorchBackend(Backend):
    """Calls the reference directly (not through the custom op): autograd gives its gradient."""

    name = "torch"

    def delegate(self, pred, gt, valid, edge_mask, eps: float, reduction: str):
        return pgm_loss_reference(pred, gt, valid, edge_mask, eps, reduction)
