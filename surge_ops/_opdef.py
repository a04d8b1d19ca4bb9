"""One declaration per op: its custom ops (forward and backward, with fakes and autograd) and its eager path.

An op of ``surge_ops`` runs its chosen backend in one of two ways. Under ``torch.compile``, fake
tensors, functorch transforms or torch modes it goes through a ``torch.library`` custom op pair,
``<name>_forward`` and ``<name>_backward``, whose schemas are all tensors and plain values; in plain
eager mode (``_dispatch.plain_eager``) it skips them and runs the backend directly, through an
``autograd.Function`` when gradients are recorded. Both ways call the backend identically. This
module builds all of it from one :class:`OpDef`::

    op = OpDef(
        "surge_ops::na2d",
        tensors=("query", "key", "value"),                   # differentiable inputs, in order
        params={"kernel_size": list[int], "scale": float},   # the other schema arguments, in order
        outputs=("out", "lse"), differentiable=("out",),     # lse: no gradient (marked so)
        fake=lambda query, key, value, kernel_size, scale: (torch.empty_like(query), ...),
        backend=dispatcher.get,                              # backend name (+ the tensors) -> backend
        config=lambda kernel_size, scale: (Window(kernel_size), scale),  # schema values -> backend's
        params_of=lambda window, scale: (list(window.kernel_size), scale),  # and back
    )

    if plain_eager(q, k, v):
        out, lse = op.eager(chosen, (q, k, v), (window, scale))
    else:
        out, lse = op.forward_op(q, k, v, *op.params_of(window, scale), chosen.name)

A backend's calls are, by default, ``forward(*tensors, *config) -> outputs`` and
``backward(*output_grads, *tensors, *outputs, *config) -> one gradient per tensor input`` (the
outputs only where ``backward_takes_outputs``); an op whose backends take them in another order
passes ``forward=`` / ``backward=`` callables with the same arguments as the defaults below.
The schemas: ``<name>_forward(*tensors, *params, backend: str) -> outputs`` and
``<name>_backward(*grads of the differentiable outputs, *tensors, *outputs, *params, backend: str)
-> one tensor per tensor input``.
"""

from __future__ import annotations

import inspect
from typing import Any, Callable, Mapping, Sequence

import torch
from torch import Tensor

from ._dispatch import records_grad


def _as_result(outputs):
    """A custom op returns a Tensor or a tuple of them (a backend may give a list)."""
    return tuple(outputs) if type(outputs) is list else outputs


def call_forward(backend, tensors: tuple, config: tuple):
    return backend.forward(*tensors, *config)


def call_backward(backend, grads: tuple, tensors: tuple, outputs: tuple, config: tuple):
    return backend.backward(*grads, *tensors, *outputs, *config)


class OpDef:
    """The custom ops and the eager ``autograd.Function`` of one op, from its declaration (module docstring).

    Attributes: ``forward_op`` and ``backward_op`` (``torch.library`` ``CustomOpDef``s, autograd
    registered on the forward), ``eager_function`` (the ``autograd.Function``), and the methods
    :meth:`eager` and :meth:`params_of`.
    """

    def __init__(
        self,
        name: str,
        *,
        tensors: Sequence[str],
        params: Mapping[str, Any],
        outputs: Sequence[str],
        fake: Callable[..., Any],
        backend: Callable[..., Any],
        config: Callable[..., tuple],
        params_of: Callable[..., tuple],
        differentiable: Sequence[str] | None = None,
        forward: Callable = call_forward,
        backward: Callable = call_backward,
        backward_takes_outputs: bool = True,
    ):
        self.name = name
        self.tensors = tuple(tensors)
        self.params = dict(params)
        self.outputs = tuple(outputs)
        self.differentiable = self.outputs if differentiable is None else tuple(differentiable)
        unknown = set(self.differentiable) - set(self.outputs)
        if unknown:
            raise ValueError(f"{name}: differentiable outputs {sorted(unknown)} are not among {self.outputs}")
        self._fake, self._backend, self._config, self._params_of = fake, backend, config, params_of
        self._forward, self._backward = forward, backward
        self.backward_takes_outputs = backward_takes_outputs
        self._grad_index = tuple(self.outputs.index(o) for o in self.differentiable)
        self._constant_index = tuple(i for i, o in enumerate(self.outputs) if o not in self.differentiable)
        self._no_grads = (None,) * (len(self.params) + 1)  # for the params and the backend name
        self.forward_op = self._define_forward()
        self.backward_op = self._define_backward()
        self.forward_op.register_autograd(self._op_backward, setup_context=self._setup_context)
        self.eager_function = self._define_eager()

    # ---- the eager path -----------------------------------------------------------------------

    def params_of(self, *config) -> tuple:
        """The schema values (``params``, in order) of the backend arguments ``config``."""
        return self._params_of(*config)

    def eager(self, backend, tensors: tuple, config: tuple):
        """The op on ``backend`` without the custom ops (for plain eager calls; see ``plain_eager``):
        through :attr:`eager_function` when autograd records, else the backend's forward alone."""
        if records_grad(*tensors):
            return self.eager_function.apply(backend, config, *tensors)
        return self._forward(backend, tensors, config)

    def _define_eager(self) -> type:
        op, n = self, len(self.tensors)

        def forward(ctx, backend, config, *tensors):
            outputs = op._forward(backend, tensors, config)
            outputs = outputs if type(outputs) is tuple else tuple(outputs) if isinstance(outputs, list) else (outputs,)
            ctx.save_for_backward(*tensors, *(outputs if op.backward_takes_outputs else ()))
            ctx.backend, ctx.config = backend, config
            ctx.set_materialize_grads(False)  # no zeros for the outputs nobody differentiates (the lse)
            if op._constant_index:
                ctx.mark_non_differentiable(*(outputs[i] for i in op._constant_index))
            return outputs if len(outputs) > 1 else outputs[0]

        def backward(ctx, *grads):
            saved = ctx.saved_tensors
            tensors, outputs = saved[:n], saved[n:]
            grads = op._backward(ctx.backend, op._output_grads(grads, outputs), tensors, outputs, ctx.config)
            return (None, None, *grads)

        title = "".join(part.capitalize() for part in self.name.split("::")[-1].split("_"))
        return type(f"Eager{title}", (torch.autograd.Function,), {
            "__doc__": f"{self.name}'s autograd straight onto the backend, for plain eager calls (surge_ops._opdef).",
            "forward": staticmethod(forward),
            "backward": staticmethod(backward),
        })

    def _output_grads(self, grads, outputs) -> tuple:
        """The incoming gradients of the differentiable outputs, contiguous; zeros where autograd gave
        none (an output that did not reach the loss; needs ``backward_takes_outputs``)."""
        return tuple([torch.zeros_like(outputs[i]) if grads[i] is None else grads[i].contiguous()
                      for i in self._grad_index])

    # ---- the custom ops -----------------------------------------------------------------------

    def _signature(self, leading: Sequence[str], n_returns: int) -> inspect.Signature:
        parameters = [inspect.Parameter(n, inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=Tensor) for n in leading]
        parameters += [inspect.Parameter(n, inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=t)
                       for n, t in (*self.params.items(), ("backend", str))]
        returns = Tensor if n_returns == 1 else tuple.__class_getitem__((Tensor,) * n_returns)
        return inspect.Signature(parameters, return_annotation=returns)

    def _custom_op(self, suffix: str, leading: Sequence[str], n_returns: int, impl: Callable, fake: Callable):
        impl.__signature__ = self._signature(leading, n_returns)
        impl.__name__ = impl.__qualname__ = f"{self.name.split('::')[-1]}_{suffix}"
        op = torch.library.custom_op(f"{self.name}_{suffix}", impl, mutates_args=())
        op.register_fake(fake)
        return op

    def _define_forward(self):
        n = len(self.tensors)
        backend_of, config_of, forward, fake_of = self._backend, self._config, self._forward, self._fake

        def impl(*args):  # args: the tensors, the params, the backend name (the schema's order)
            tensors = args[:n]
            return _as_result(forward(backend_of(args[-1], *tensors), tensors, config_of(*args[n:-1])))

        def fake(*args):
            return _as_result(fake_of(*args[:-1]))

        return self._custom_op("forward", self.tensors, len(self.outputs), impl, fake)

    def _define_backward(self):
        g, n = len(self.differentiable), len(self.tensors)
        o = g + n + (len(self.outputs) if self.backward_takes_outputs else 0)
        backend_of, config_of, backward = self._backend, self._config, self._backward

        def impl(*args):  # args: the output grads, the tensors, the outputs, the params, the backend name
            tensors = args[g:g + n]
            result = backward(backend_of(args[-1], *tensors), args[:g], tensors, args[g + n:o],
                              config_of(*args[o:-1]))
            return tuple(result) if n > 1 else result[0]

        def fake(*args):
            grads = tuple([torch.empty_like(t) for t in args[g:g + n]])
            return grads if n > 1 else grads[0]

        leading = (*(f"grad_{o}" for o in self.differentiable), *self.tensors,
                   *(self.outputs if self.backward_takes_outputs else ()))
        return self._custom_op("backward", leading, n, impl, fake)

    def _setup_context(self, ctx, inputs, output):
        n = len(self.tensors)
        outputs = output if isinstance(output, tuple) else (output,)
        ctx.params = inputs[n:]  # the schema values and the backend name
        ctx.save_for_backward(*inputs[:n], *(outputs if self.backward_takes_outputs else ()))
        if self._constant_index:
            ctx.mark_non_differentiable(*(outputs[i] for i in self._constant_index))

    def _op_backward(self, ctx, *grads):
        saved = ctx.saved_tensors
        result = self.backward_op(*self._output_grads(grads, saved[len(self.tensors):]), *saved, *ctx.params)
        return (*result, *self._no_grads) if isinstance(result, tuple) else (result, *self._no_grads)
