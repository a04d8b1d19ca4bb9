"""One declaration per op: its custom ops (forward and backward, with fakes and autograd) and its eager path.

An op of ``surge_ops`` runs its chosen backend in one of two ways. Under ``torch.compile``, fake
tensors, functorch transforms or torch modes it goes through a ``torch.library`` custom op pair,
``<name>_forward`` and ``<name>_backward``, whose schemas are all tensors and plain values; in plain
eager mode (``_dispatch.plain_eager``) it skips them and runs the backend directly, through an
``autograd.Function`` when gradients are recorded. Both ways call the backend identically. This
module builds all of it from one :class:`OpDef`::

    op = OpDef(
        "surge_ops::na2d",
        tensors=("query", "key", "value"),                   # tensor inputs, in order
        params={"kernel_size": list[int], "scale": float},   # the other schema arguments, in order
        outputs=("out", "lse"), differentiable=("out",),     # lse: no gradient (marked so)
        fake=lambda query, key, value, kernel_size, scale: (torch.empty_like(query), ...),
        backend=dispatcher,            # its backends by name; or a callable (name, *tensors) -> backend
        config=lambda kernel_size, scale: (Window(kernel_size), scale),  # schema values -> backend's
        params_of=lambda window, scale: (list(window.kernel_size), scale),  # and back
    )

    if plain_eager(q, k, v):
        out, lse = op.eager(chosen, (q, k, v), (window, scale))
    else:
        out, lse = op.forward_op(q, k, v, *op.params_of(window, scale), chosen.name)

``backend`` is the op's Dispatcher (the custom ops find their backend by name) or, where the name alone
does not tell (na's three ranks share the general op), a callable ``(name, *tensors) -> backend``.
A backend's calls are, by default, ``forward(*tensors, *config) -> outputs`` and
``backward(*output_grads, *tensors, *outputs, *config) -> one gradient per grad input`` (the
outputs only where ``backward_takes_outputs``); an op whose backends take them in another order
passes ``forward=`` / ``backward=`` callables with the same arguments as the defaults below.
The schemas: ``<name>_forward(*tensors, *params, backend: str) -> outputs`` and
``<name>_backward(*grads of the differentiable outputs, *tensors, *outputs, *params, backend: str)
-> one tensor per grad input``. A fake takes the forward schema's arguments but the backend name
(:meth:`OpDef.arguments` names them).

What else a declaration may say (each only where an op needs it):

* a **group** of tensors: an entry of ``tensors`` that is a ``NamedTuple`` class (``NADBlockWeights``)
  stands for its fields, each a tensor of the schemas, and reaches the backend as one value of that
  class, built from them (the op and the eager path pass the fields flat, as the custom op takes them);
* ``optional``: tensor inputs that may be ``None`` (``Tensor?`` in the schemas; pgm's ``edge_mask``);
* ``grad_inputs``: the tensor inputs that get a gradient (default: all); the others (labels, masks) get
  ``None``, and a backward returns one gradient per grad input, in order;
* ``formula``: an op whose forward already computes what its backward needs (pgm's forward returns
  d loss / d pred) has no backward custom op: ``formula(output_grads, outputs)`` (torch ops, traced
  as they are) gives one gradient per grad input, and only the outputs are saved for it.
"""

from __future__ import annotations

import functools
import inspect
from typing import Any, Callable, Mapping, Optional, Sequence

import torch
from torch import Tensor

from ._autocast import outside_autocast
from ._dispatch import Dispatcher, records_grad


def _as_result(outputs):
    """A custom op returns a Tensor or a tuple of them (a backend may give a list)."""
    return tuple(outputs) if type(outputs) is list else outputs


def call_forward(backend, tensors: tuple, config: tuple):
    return backend.forward(*tensors, *config)


def call_backward(backend, grads: tuple, tensors: tuple, outputs: tuple, config: tuple):
    return backend.backward(*grads, *tensors, *outputs, *config)


def _grouping(entries):
    """(the flat tensor names of ``tensors``' entries, the function that builds the backend's arguments
    from the flat tensors or None where no entry is a group, and (k, make) where the entries are k
    plain tensors then one group, built by ``make`` from the rest: the quick case, packed inline)."""
    names, layout = [], []
    for entry in entries:
        if isinstance(entry, str):
            layout.append((len(names), None))
            names.append(entry)
        else:
            fields = tuple(entry._fields)
            # tuple.__new__ on the class is what NamedTuple._make does (less its length check: the
            # slice has the fields' length by construction), without a Python frame
            layout.append((slice(len(names), len(names) + len(fields)), functools.partial(tuple.__new__, entry)))
            names.extend(fields)
    if all(make is None for _, make in layout):
        return tuple(names), None, None
    trailing = None
    if all(make is None for _, make in layout[:-1]):
        trailing = (len(layout) - 1, layout[-1][1])

    def pack(tensors: tuple) -> tuple:
        return tuple([tensors[at] if make is None else make(tensors[at]) for at, make in layout])

    return tuple(names), pack, trailing


class OpDef:
    """The custom ops and the eager ``autograd.Function`` of one op, from its declaration (module docstring).

    Attributes: ``forward_op`` and ``backward_op`` (``torch.library`` ``CustomOpDef``s, autograd
    registered on the forward; ``backward_op`` is None for an op with a ``formula``),
    ``eager_function`` (the ``autograd.Function``), ``tensors`` (the flat tensor names, groups
    expanded), and the methods :meth:`eager` and :meth:`params_of`.
    """

    def __init__(
        self,
        name: str,
        *,
        tensors: Sequence[Any],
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
        optional: Sequence[str] = (),
        grad_inputs: Sequence[str] | None = None,
        formula: Callable | None = None,
    ):
        self.name = name
        self.tensors, self._pack, self._trailing_group = _grouping(tensors)
        self.params = dict(params)
        self.outputs = tuple(outputs)
        self.differentiable = self.outputs if differentiable is None else tuple(differentiable)
        unknown = set(self.differentiable) - set(self.outputs)
        if unknown:
            raise ValueError(f"{name}: differentiable outputs {sorted(unknown)} are not among {self.outputs}")
        self.optional = tuple(optional)
        self.grad_inputs = self.tensors if grad_inputs is None else tuple(grad_inputs)
        unknown = (set(self.optional) | set(self.grad_inputs)) - set(self.tensors)
        if unknown:
            raise ValueError(f"{name}: optional or grad inputs {sorted(unknown)} are not among {self.tensors}")
        if len(self.differentiable) < len(self.outputs) and not (backward_takes_outputs or formula):
            raise ValueError(f"{name}: outputs without gradient need backward_takes_outputs (the backward gets "
                             "zeros of a differentiable output that missed the loss from the saved outputs)")
        if set(self.optional) & set(self.grad_inputs):
            raise ValueError(f"{name}: optional inputs {self.optional} cannot take a gradient (list grad_inputs)")
        self._fake, self._backend, self._config, self._params_of = fake, backend, config, params_of
        self._forward, self._backward, self._formula = forward, backward, formula
        self.backward_takes_outputs = backward_takes_outputs
        self._grad_index = tuple(self.outputs.index(o) for o in self.differentiable)
        self._constant_index = tuple(i for i, o in enumerate(self.outputs) if o not in self.differentiable)
        # positions of the grad inputs among the tensors (None: all of them)
        self._input_index = (None if self.grad_inputs == self.tensors
                             else tuple(self.tensors.index(t) for t in self.grad_inputs))
        self._no_grads = (None,) * (len(self.params) + 1)  # for the params and the backend name
        self._call_forward, self._call_backward = self._callers()
        # backend= a Dispatcher: its backends by name alone (one call less a custom op)
        self._by_name = backend.get if isinstance(backend, Dispatcher) else None
        if self._by_name is not None:
            self._backend = lambda name, *tensors: self._by_name(name)
        self._inline_group = (self._trailing_group if self._forward is call_forward and self._backward is call_backward
                              else None)
        self.forward_op = self._define_forward()
        self.backward_op = None if formula is not None else self._define_backward()
        self.forward_op.register_autograd(self._define_op_backward(), setup_context=self._define_setup_context())
        self.eager_function = self._define_eager()
        self._merge = self._merger()

    def _callers(self) -> tuple[Callable, Callable]:
        """The declared forward and backward calls on the flat tensors (groups built on the way)."""
        forward, backward, pack = self._forward, self._backward, self._pack
        if pack is None:
            return forward, backward
        if forward is call_forward and backward is call_backward and self._trailing_group is not None:
            k, make = self._trailing_group  # the quick case, packed inline

            def call_grouped_forward(backend, tensors, config):
                return backend.forward(*tensors[:k], make(tensors[k:]), *config)

            def call_grouped_backward(backend, grads, tensors, outputs, config):
                return backend.backward(*grads, *tensors[:k], make(tensors[k:]), *outputs, *config)

            return call_grouped_forward, call_grouped_backward
        if forward is call_forward:
            def call_packed_forward(backend, tensors, config):
                return backend.forward(*pack(tensors), *config)
        else:
            def call_packed_forward(backend, tensors, config):
                return forward(backend, pack(tensors), config)
        if backward is call_backward:
            def call_packed_backward(backend, grads, tensors, outputs, config):
                return backend.backward(*grads, *pack(tensors), *outputs, *config)
        else:
            def call_packed_backward(backend, grads, tensors, outputs, config):
                return backward(backend, grads, pack(tensors), outputs, config)
        return call_packed_forward, call_packed_backward

    def _all_inputs(self, grads) -> tuple:
        """One gradient (or None) per tensor input, from one per grad input."""
        if self._input_index is None:
            return tuple(grads)
        result = [None] * len(self.tensors)
        for at, grad in zip(self._input_index, grads):
            result[at] = grad
        return tuple(result)

    # ---- the eager path -----------------------------------------------------------------------

    def params_of(self, *config) -> tuple:
        """The schema values (``params``, in order) of the backend arguments ``config``."""
        return self._params_of(*config)

    def arguments(self, *args) -> dict[str, Any]:
        """The forward schema's arguments (a fake's: the tensors, then the params) by name."""
        return dict(zip((*self.tensors, *self.params), args))

    def eager(self, backend, tensors: tuple, config: tuple):
        """The op on ``backend`` without the custom ops (for plain eager calls; see ``plain_eager``):
        through :attr:`eager_function` when autograd records, else the backend's forward alone.
        ``tensors`` are flat (a group's fields one by one, ``None`` for an absent optional one). The
        backend runs outside autocast, as inside the custom ops (``_autocast.outside_autocast``)."""
        return outside_autocast(tensors[0].device.type, self._eager, backend, tensors, config)

    def _eager(self, backend, tensors: tuple, config: tuple):
        index = self._input_index
        if records_grad(*tensors) if index is None else records_grad(*[tensors[i] for i in index]):
            if not self._constant_index:
                return self.eager_function.apply(backend, config, None, *tensors)
            constants: list = []
            result = self.eager_function.apply(backend, config, constants, *tensors)
            return (result, *constants) if self._merge is None else self._merge(result, constants)
        if self._inline_group is not None:  # what _call_forward does, one call less
            k, make = self._inline_group
            return backend.forward(*tensors[:k], make(tensors[k:]), *config)
        return self._call_forward(backend, tensors, config)

    def _merger(self) -> Optional[Callable[[Any, list], tuple]]:
        """(the eager Function's differentiable outputs, the others) -> the outputs in declared order;
        None for the quick case, one differentiable output and then the others (every op so far)."""
        g = len(self.differentiable)
        if g == 1 and self._grad_index == (0,):
            return None
        if self._grad_index == tuple(range(g)):
            return lambda result, constants: (*result, *constants)
        order = [("d", self._grad_index.index(i)) if i in self._grad_index else ("c", self._constant_index.index(i))
                 for i in range(len(self.outputs))]

        def merge(result, constants):
            result = (result,) if g == 1 else result
            return tuple([result[at] if kind == "d" else constants[at] for kind, at in order])

        return merge

    def _define_eager(self) -> type:
        """The ``autograd.Function`` of the eager path. Its outputs are the differentiable ones only: the
        others (the lse, pgm's gradient) leave through the ``constants`` list :meth:`eager` passes, so
        they carry no autograd history without being marked (and cost no output edge)."""
        op, n, g = self, len(self.tensors), len(self.differentiable)
        formula, call_forward_, call_backward_ = self._formula, self._call_forward, self._call_backward
        grad_index, constant_index, first_grad = self._grad_index, self._constant_index, self._grad_index[0]
        all_inputs = None if self._input_index is None else self._all_inputs
        saves_outputs = formula is not None or self.backward_takes_outputs

        quick = formula is None and saves_outputs and grad_index == (0,) and constant_index == (1,)
        inline = self._forward is call_forward and self._backward is call_backward and (
            self._pack is None or self._trailing_group is not None)
        k, make = self._trailing_group if self._pack is not None and inline else (n, None)

        def pair_forward(ctx, backend, config, constants, *tensors):  # (out, lse)
            out, lse = call_forward_(backend, tensors, config)
            ctx.save_for_backward(*tensors, out, lse)
            ctx.backend, ctx.config = backend, config
            constants.append(lse)
            return out

        def grouped_pair_forward(ctx, backend, config, constants, *tensors):  # (out, lse), the group built inline
            out, lse = backend.forward(*tensors[:k], make(tensors[k:]), *config)
            ctx.save_for_backward(*tensors, out, lse)
            ctx.backend, ctx.config = backend, config
            constants.append(lse)
            return out

        def forward(ctx, backend, config, constants, *tensors):
            outputs = call_forward_(backend, tensors, config)
            outputs = outputs if type(outputs) is tuple else tuple(outputs) if isinstance(outputs, list) else (outputs,)
            if formula is None:
                ctx.save_for_backward(*tensors, *(outputs if saves_outputs else ()))
            else:
                ctx.save_for_backward(*outputs)
            ctx.backend, ctx.config = backend, config
            if constant_index:
                constants.extend([outputs[i] for i in constant_index])
                return outputs[first_grad] if g == 1 else tuple([outputs[i] for i in grad_index])
            return outputs if len(outputs) > 1 else outputs[0]

        # autograd materialises zeros for a differentiable output that missed the loss
        def grouped_backward(ctx, grad):
            saved = ctx.saved_tensors
            return (None, None, None, *ctx.backend.backward(grad.contiguous(), *saved[:k], make(saved[k:n]), *saved[n:],
                                                            *ctx.config))

        if quick:
            forward = grouped_pair_forward if make is not None else pair_forward
        if formula is None and all_inputs is None and g == 1 and make is not None:
            backward = grouped_backward
        elif formula is None and all_inputs is None and g == 1:  # the quick case
            def backward(ctx, grad):
                saved = ctx.saved_tensors
                return (None, None, None, *call_backward_(ctx.backend, (grad.contiguous(),), saved[:n], saved[n:],
                                                          ctx.config))
        elif formula is None:
            def backward(ctx, *grads):
                saved = ctx.saved_tensors
                result = call_backward_(ctx.backend, tuple([grad.contiguous() for grad in grads]), saved[:n],
                                        saved[n:], ctx.config)
                return (None, None, None, *(result if all_inputs is None else all_inputs(result)))
        else:
            def backward(ctx, *grads):
                saved = ctx.saved_tensors
                result = formula(tuple([grad.contiguous() for grad in grads]), saved)
                return (None, None, None, *(result if all_inputs is None else all_inputs(result)))

        def backward_outside_autocast(ctx, *grads):  # a backward run inside an autocast region (CPU autograd)
            return outside_autocast(grads[0].device.type, backward, ctx, *grads)

        title = "".join(part.capitalize() for part in op.name.split("::")[-1].split("_"))
        return type(f"Eager{title}", (torch.autograd.Function,), {
            "__doc__": f"{op.name}'s autograd straight onto the backend, for plain eager calls (surge_ops._opdef).",
            "forward": staticmethod(forward),
            "backward": staticmethod(backward_outside_autocast),
        })

    def _output_grads(self, grads, outputs) -> tuple:
        """The custom op's incoming gradients of the differentiable outputs, contiguous; zeros where
        autograd gave none (an output that did not reach the loss)."""
        if len(self._grad_index) == 1:
            grad = grads[self._grad_index[0]]
            return (torch.zeros_like(outputs[self._grad_index[0]]) if grad is None else grad.contiguous(),)
        return tuple([torch.zeros_like(outputs[i]) if grads[i] is None else grads[i].contiguous()
                      for i in self._grad_index])

    # ---- the custom ops -----------------------------------------------------------------------

    def _signature(self, leading: Sequence[str], n_returns: int) -> inspect.Signature:
        parameters = [inspect.Parameter(n, inspect.Parameter.POSITIONAL_OR_KEYWORD,
                                        annotation=Optional[Tensor] if n in self.optional else Tensor)
                      for n in leading]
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
        backend_of, config_of, forward, fake_of = self._backend, self._config, self._call_forward, self._fake

        def impl(*args):  # args: the tensors, the params, the backend name (the schema's order)
            tensors = args[:n]
            result = forward(backend_of(args[-1], *tensors), tensors, config_of(*args[n:-1]))
            return tuple(result) if type(result) is list else result  # (_as_result, inline)

        if self._by_name is not None and self._inline_group is not None:  # the quick case: one call each
            get, (k, make) = self._by_name, self._inline_group

            def impl(*args):  # noqa: F811 (the same, with the backend found by name and the group built inline)
                result = get(args[-1]).forward(*args[:k], make(args[k:n]), *config_of(*args[n:-1]))
                return tuple(result) if type(result) is list else result
        elif self._by_name is not None and self._pack is None and self._forward is call_forward:
            get = self._by_name

            def impl(*args):  # noqa: F811 (the same, with the backend found by name)
                result = get(args[-1]).forward(*args[:n], *config_of(*args[n:-1]))
                return tuple(result) if type(result) is list else result

        def fake(*args):
            return _as_result(fake_of(*args[:-1]))

        return self._custom_op("forward", self.tensors, len(self.outputs), impl, fake)

    def _define_backward(self):
        g, n, r = len(self.differentiable), len(self.tensors), len(self.grad_inputs)
        o = g + n + (len(self.outputs) if self.backward_takes_outputs else 0)
        backend_of, config_of, backward = self._backend, self._config, self._call_backward
        grad_at = range(g, g + n) if self._input_index is None else [g + i for i in self._input_index]

        def impl(*args):  # args: the output grads, the tensors, the outputs, the params, the backend name
            tensors = args[g:g + n]
            result = backward(backend_of(args[-1], *tensors), args[:g], tensors, args[g + n:o],
                              config_of(*args[o:-1]))
            return tuple(result) if r > 1 else result[0]

        if self._by_name is not None and self._inline_group is not None:  # the quick case: one call each
            get, (k, make) = self._by_name, self._inline_group
            gk = g + k

            def impl(*args):  # noqa: F811 (the same, with the backend found by name and the group built inline)
                result = get(args[-1]).backward(*args[:gk], make(args[gk:g + n]), *args[g + n:o],
                                                *config_of(*args[o:-1]))
                return tuple(result) if r > 1 else result[0]
        elif self._by_name is not None and self._pack is None and self._backward is call_backward:
            get = self._by_name

            def impl(*args):  # noqa: F811 (the same, with the backend found by name)
                result = get(args[-1]).backward(*args[:o], *config_of(*args[o:-1]))
                return tuple(result) if r > 1 else result[0]

        def fake(*args):
            grads = tuple([torch.empty_like(args[i]) for i in grad_at])
            return grads if r > 1 else grads[0]

        leading = (*(f"grad_{o}" for o in self.differentiable), *self.tensors,
                   *(self.outputs if self.backward_takes_outputs else ()))
        return self._custom_op("backward", leading, r, impl, fake)

    def _define_setup_context(self) -> Callable:
        n, constant_index, formula = len(self.tensors), self._constant_index, self._formula
        saves_outputs = self.backward_takes_outputs

        if formula is None and saves_outputs and len(constant_index) == 1:  # (out, lse): quick
            (constant,) = constant_index

            def setup_outputs_context(ctx, inputs, output):
                ctx.params = inputs[n:]  # the schema values and the backend name
                ctx.save_for_backward(*inputs[:n], *output)
                ctx.mark_non_differentiable(output[constant])

            return setup_outputs_context

        def setup_context(ctx, inputs, output):
            outputs = output if type(output) is tuple else (output,)
            ctx.params = inputs[n:]  # the schema values and the backend name
            if formula is not None:
                ctx.save_for_backward(*outputs)
            elif saves_outputs:
                ctx.save_for_backward(*inputs[:n], *outputs)
            else:
                ctx.save_for_backward(*inputs[:n])
            if constant_index:
                ctx.mark_non_differentiable(*[outputs[i] for i in constant_index])

        return setup_context

    def _define_op_backward(self) -> Callable:
        n, no_grads, output_grads = len(self.tensors), self._no_grads, self._output_grads
        all_inputs = (lambda grads: grads) if self._input_index is None else self._all_inputs
        if self._formula is None:
            backward_op, single = self.backward_op, len(self.grad_inputs) == 1
            if self._input_index is None and not single and len(self._grad_index) == 1:  # the quick case
                first = self._grad_index[0]

                def quick_op_backward(ctx, *grads):
                    saved = ctx.saved_tensors
                    grad = grads[first]
                    grad = torch.zeros_like(saved[n + first]) if grad is None else grad.contiguous()
                    return (*backward_op(grad, *saved, *ctx.params), *no_grads)

                return quick_op_backward

            def op_backward(ctx, *grads):
                saved = ctx.saved_tensors
                result = backward_op(*output_grads(grads, saved[n:]), *saved, *ctx.params)
                return (*all_inputs((result,) if single else result), *no_grads)

            return op_backward
        formula = self._formula
        index = range(n) if self._input_index is None else self._input_index
        nothing = (None,) * len(self.grad_inputs)

        def formula_backward(ctx, *grads):
            saved = ctx.saved_tensors
            if any(ctx.needs_input_grad[i] for i in index):
                result = formula(output_grads(grads, saved), saved)
            else:  # nothing to differentiate (a direct call on inputs without grad)
                result = nothing
            return (*all_inputs(result), *no_grads)

        return formula_backward
