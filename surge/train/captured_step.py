"""A whole training step -- forward, loss, backward, optimizer step -- captured into one CUDA graph.

An eager bf16 training step of either decoder spends more time launching its kernels than running
them (docs/performance.md: NAD 39 ms of host time against 19 ms of kernels on an H100, ConvStack-L
17 against 12). When a step's shapes repeat, a CUDA graph records those launches once and replays
them with one call, so the step costs its kernels' time. :class:`CapturedStep` is that graph, on
the pattern of PyTorch's whole-network capture:

* the inputs are copied into static buffers that the graph reads (``step(*inputs)`` copies in);
* ``warmup`` eager steps run first on a side stream: lazy initialisation, cuBLAS workspaces, Triton's
  autotuning and the optimizer's state must exist before the capture. **They are real steps**: the
  parameters and the optimizer state move ``warmup`` steps at construction (the capture only records
  its kernels; the first call runs them);
* the gradients are set to None before the capture, so the captured backward writes them (not adds
  to them) each replay; they live in the graph's memory from then on (``gradients``);
* the optimizer must take part in capture: ``capturable=True`` for Adam/AdamW (its step count then
  lives on the GPU). A learning rate given as a Python float is baked into the graph; give it as a
  tensor and change it in place to schedule it (not yet covered by a GPU test).

What a captured step cannot do: anything that syncs with the host (``.item()``, ``bool(tensor)``,
a data-dependent shape), a shape that changes between calls (capture one ``CapturedStep`` per
shape), a parameter or optimizer state replaced rather than updated in place (``load_state_dict``
into fresh tensors). Before constructing one, drop every tensor that still holds an earlier eager
step's autograd graph (an undetached loss): it keeps the parameters' gradient accumulators, and the
stream they were made on, alive into the capture, which then fails. A failed capture raises, and
leaves torch's CUDA random generator unusable in that process (a torch limitation): start a new
one. On a CPU, or with ``capture=False``, the same contract runs eagerly -- what the CPU tests check.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import torch
from torch import Tensor
from torch.utils._pytree import tree_map

from surge import validation as check

__all__ = ["CapturedStep"]


def _parameters(optimizer: torch.optim.Optimizer) -> list[Tensor]:
    return [p for group in optimizer.param_groups for p in group["params"]]


class CapturedStep:
    """``step(*inputs)`` -- forward, loss, ``backward()`` and ``optimizer.step()``, returning what it
    likes (the loss) -- run once per call on static copies of the inputs: replayed from a CUDA graph
    when ``capture`` is on and the inputs are on a GPU, eagerly otherwise. The gradients are zeroed
    here, not in ``step``. Returns clones of ``step``'s tensor outputs."""

    def __init__(self, step: Callable[..., Any], inputs: Sequence[Tensor], optimizer: torch.optim.Optimizer, *,
                 warmup: int = 3, capture: bool = True):
        if not callable(step):
            raise check.InvalidType("step", "must be callable (forward, loss, backward, optimizer step)", step)
        if not isinstance(optimizer, torch.optim.Optimizer):
            raise check.InvalidType("optimizer", "must be a torch.optim.Optimizer", optimizer)
        inputs = list(inputs)
        if not inputs or not all(isinstance(t, Tensor) for t in inputs):
            raise check.InvalidType("inputs", "must be a non-empty sequence of tensors", inputs)
        check.integer_at_least("warmup", warmup, 1)
        capture = check.boolean("capture", capture)
        self.step, self.optimizer = step, optimizer
        self.parameters = _parameters(optimizer)
        self.static_inputs = [t.detach().clone() for t in inputs]
        self.graph = None
        self.gradients: list[Tensor | None] = []
        if capture and all(t.device.type == "cuda" for t in inputs):
            not_capturable = [i for i, group in enumerate(optimizer.param_groups) if group.get("capturable") is False]
            if not_capturable:
                raise check.InvalidValue(
                    "optimizer", f"must be made with capturable=True for a captured step (param_groups {not_capturable} "
                    f"have capturable=False: {type(optimizer).__name__}(..., capturable=True))", optimizer)
            self._capture(warmup)

    def _capture(self, warmup: int) -> None:
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            for _ in range(warmup):
                self.optimizer.zero_grad(set_to_none=True)
                self.step(*self.static_inputs)  # its outputs dropped: nothing of a warm-up graph outlives it
        torch.cuda.current_stream().wait_stream(side)
        self.optimizer.zero_grad(set_to_none=True)
        self.graph = torch.cuda.CUDAGraph()
        try:
            with torch.cuda.graph(self.graph):
                self.static_outputs = self.step(*self.static_inputs)
        except Exception as error:
            self.graph = None
            raise RuntimeError(f"the training step could not be captured into a CUDA graph ({type(error).__name__}: "
                               f"{str(error).splitlines()[0] if str(error) else ''}); run it with capture=False") from error
        # the graph writes these each replay (its optimizer step reads them): kept, whatever .grad says later
        self.gradients = [p.grad for p in self.parameters]

    def __call__(self, *inputs: Tensor) -> Any:
        if len(inputs) != len(self.static_inputs):
            raise TypeError(f"inputs: the step was made for {len(self.static_inputs)} inputs, got {len(inputs)}")
        for i, (static, new) in enumerate(zip(self.static_inputs, inputs)):
            if not isinstance(new, Tensor) or new.shape != static.shape or new.dtype != static.dtype:
                raise check.InvalidValue(f"inputs[{i}]", f"must have the shape {tuple(static.shape)} and dtype "
                                         f"{static.dtype} the step was made for (one CapturedStep per shape)", new)
            static.copy_(new)
        if self.graph is None:
            self.optimizer.zero_grad(set_to_none=True)
            return self.step(*self.static_inputs)
        self.graph.replay()
        for parameter, gradient in zip(self.parameters, self.gradients):
            if parameter.grad is not gradient:  # an eager step in between rebinds .grad: show this step's
                parameter.grad = gradient
        return tree_map(lambda t: t.clone() if isinstance(t, Tensor) else t, self.static_outputs)

    @property
    def captured(self) -> bool:
        """Whether calls replay a CUDA graph (else each runs the step eagerly)."""
        return self.graph is not None

    def state_tensors(self) -> list[Tensor]:
        """The tensors a step changes in place: the parameters and the optimizer's state (a snapshot of
        these, copied back, puts the training where it was)."""
        state = [t for s in self.optimizer.state.values() for t in s.values() if isinstance(t, Tensor)]
        return [*self.parameters, *state]
