"""One checker per concept, shared by every public entry point of ``surge_ops`` and ``surge``.

Each checker takes the argument's name and its value, returns the value normalised (a Python
``int``/``float``/``bool``/``tuple``) and otherwise raises :class:`InvalidValue` (a ``ValueError``) or
:class:`InvalidType` (a ``TypeError``) whose message names the argument, shows the value and says what
is allowed: ``steps must be an int >= 1, got 0``. Both derive from :class:`InvalidArgument`, which a
command line catches to print one line instead of a traceback; :meth:`InvalidArgument.within` prefixes
the name with where it sits (``model.points_head.depth``).

This module lives in ``surge_ops`` (the lower layer) so that the ops use the same checkers as the model,
the trainer and the CLI; ``surge.validation`` is the same module for ``surge``'s callers.
"""

from __future__ import annotations

import functools
import math
import numbers
from typing import Any, Callable, Iterable

__all__ = [
    "InvalidArgument", "InvalidValue", "InvalidType", "show",
    "real", "positive", "non_negative", "in_range", "integer", "integer_at_least", "at_least", "boolean", "choice",
    "string", "optional", "sequence", "mapping", "interval", "keywords", "argument_type",
]


class InvalidArgument(Exception):
    """An argument a caller can fix. ``name`` is the argument (a dotted path inside configs)."""

    def __init__(self, name: str, requirement: str, value: Any = None, *, shown: str | None = None):
        self.name, self.requirement = name, requirement
        self.shown = show(value) if shown is None else shown
        super().__init__(f"{name} {requirement}, got {self.shown}")

    def within(self, prefix: str) -> "InvalidArgument":
        """The same error with ``prefix.`` in front of the name (a list index joins without the dot)."""
        joined = f"{prefix}{self.name}" if not self.name or self.name.startswith("[") else f"{prefix}.{self.name}"
        return type(self)(joined, self.requirement, shown=self.shown)

    def __reduce__(self):  # picklable (multiprocessing, DDP workers) despite the keyword-only argument
        return _rebuild, (type(self), self.name, self.requirement, self.shown)


def _rebuild(cls, name, requirement, shown):
    return cls(name, requirement, shown=shown)


class InvalidValue(InvalidArgument, ValueError):
    """The right type, outside what is allowed."""


class InvalidType(InvalidArgument, TypeError):
    """Not of a type that is allowed."""


def show(value: Any, limit: int = 80) -> str:
    """A short description of a value for an error message (tensors and arrays by shape and dtype)."""
    if not isinstance(value, (numbers.Number, str)):
        shape, dtype = getattr(value, "shape", None), getattr(value, "dtype", None)
        if shape is not None and dtype is not None and len(shape) > 0:
            return f"{type(value).__name__} of shape {tuple(shape)} and dtype {dtype}"
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _is_real(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _is_bool(value) -> bool:
    kind = type(value)  # numpy's bool scalar (numpy.bool_, numpy.bool) without importing numpy
    return isinstance(value, bool) or (kind.__module__ == "numpy" and kind.__name__ in ("bool_", "bool"))


def _finite(value) -> bool:
    # Comparisons rather than math.isfinite: torch.compile traces them on symbolic floats (a guard),
    # where math.isfinite would break the graph.
    return value == value and value != math.inf and value != -math.inf


def real(name: str, value, *, finite: bool = True) -> float:
    """A real number (int or float, numpy scalars too; not a bool), finite unless ``finite=False``."""
    if not _is_real(value):
        raise InvalidType(name, "must be a number", value)
    if finite and not _finite(value):
        raise InvalidValue(name, "must be a finite number", value)
    return float(value)


def positive(name: str, value) -> float:
    """A finite real > 0."""
    if not (real(name, value, finite=False) > 0 and _finite(value)):
        raise InvalidValue(name, "must be a finite number > 0", value)
    return float(value)


def non_negative(name: str, value) -> float:
    """A finite real >= 0."""
    if not (real(name, value, finite=False) >= 0 and _finite(value)):
        raise InvalidValue(name, "must be a finite number >= 0", value)
    return float(value)


def _bounds(low, high, inclusive) -> tuple[bool, bool, str]:
    closed_low, closed_high = (inclusive, inclusive) if isinstance(inclusive, bool) else inclusive
    text = f"{'[' if closed_low else '('}{low:g}, {high:g}{']' if closed_high else ')'}"
    return closed_low, closed_high, text


def in_range(name: str, value, low: float, high: float, *, inclusive: bool | tuple[bool, bool] = True) -> float:
    """A real in [low, high] (``inclusive`` per end: ``(True, False)`` is [low, high)). An infinite
    bound allows infinite values on that side; otherwise the value must be finite."""
    closed_low, closed_high, text = _bounds(low, high, inclusive)
    number = real(name, value, finite=False)
    above = number >= low if closed_low else number > low
    below = number <= high if closed_high else number < high
    if not (above and below):
        raise InvalidValue(name, f"must be a number in {text}", value)
    return number


def integer(name: str, value) -> int:
    """An int (numpy integers too; not a bool, not a float such as 3.0)."""
    if type(value) is int:  # the common case, without the ABC checks below (host time per op call)
        return value
    if not isinstance(value, numbers.Integral) or _is_bool(value):
        raise InvalidType(name, "must be an int", value)
    return int(value)


def integer_at_least(name: str, value, minimum: int) -> int:
    value = integer(name, value)
    if value < minimum:
        raise InvalidValue(name, f"must be an int >= {minimum}", value)
    return value


def at_least(minimum: int) -> Callable[[str, Any], int]:
    """``integer_at_least`` with its bound fixed: an item checker for ``sequence`` and ``interval``."""
    return functools.partial(integer_at_least, minimum=minimum)


def boolean(name: str, value) -> bool:
    """True or False (numpy bools too). Strings such as "no" and numbers such as 0 are refused."""
    if type(value) is bool:
        return value
    if not _is_bool(value):
        raise InvalidType(name, "must be a bool (true or false)", value)
    return bool(value)


_SCALARS = (str, numbers.Number, type(None))


def choice(name: str, value, allowed: Iterable):
    """One of ``allowed`` (strings, numbers or None, compared with ==; a bool never matches 0 or 1)."""
    allowed = tuple(allowed)
    if isinstance(value, _SCALARS) or _is_bool(value):
        for option in allowed:
            if _is_bool(value) == _is_bool(option) and value == option:
                return option
    raise InvalidValue(name, f"must be one of {', '.join(map(repr, allowed))}", value)


def string(name: str, value, *, empty: bool = False) -> str:
    if not isinstance(value, str):
        raise InvalidType(name, "must be a string", value)
    if not empty and not value:
        raise InvalidValue(name, "must be a non-empty string", value)
    return value


def optional(check: Callable, name: str, value, *args, **kwargs):
    """None, or what ``check(name, value, *args, **kwargs)`` accepts."""
    return None if value is None else check(name, value, *args, **kwargs)


def sequence(name: str, value, check: Callable[[str, Any], Any] | None = None, *, length: int | None = None,
             min_length: int = 0) -> tuple:
    """A list or tuple (a string is not a sequence of its characters here), each item passed through
    ``check(f"{name}[i]", item)``."""
    if not isinstance(value, (list, tuple)):
        raise InvalidType(name, "must be a list" + (f" of {length}" if length is not None else ""), value)
    if length is not None and len(value) != length:
        raise InvalidValue(name, f"must have {length} entries", value)
    if len(value) < min_length:
        raise InvalidValue(name, f"must have at least {min_length} entr{'y' if min_length == 1 else 'ies'}", value)
    return tuple(check(f"{name}[{i}]", item) if check is not None else item for i, item in enumerate(value))


def mapping(name: str, value) -> dict:
    if not isinstance(value, dict):
        raise InvalidType(name, "must be a mapping", value, shown=f"{type(value).__name__} {show(value)}")
    return value


def interval(name: str, value, check: Callable[[str, Any], Any]) -> tuple:
    """A pair [low, high] of values that ``check`` accepts, with low <= high."""
    low, high = sequence(name, value, check, length=2)
    if low > high:
        raise InvalidValue(name, "must be [low, high] with low <= high", value)
    return low, high


def keywords(name: str, values: dict, target: Callable) -> dict:
    """``values`` as keyword arguments of ``target`` (a function or class): every key one of its
    parameters, every required parameter given. The errors name ``name.key``."""
    import inspect

    parameters = inspect.signature(target).parameters
    if any(p.kind is p.VAR_KEYWORD for p in parameters.values()):
        return values
    accepted = [n for n, p in parameters.items() if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
    title = getattr(target, "__name__", "it")
    for key, value in values.items():
        if key not in accepted:
            raise InvalidValue(f"{name}.{key}" if name else key,
                               f"is not an argument of {title} (its arguments: {', '.join(accepted)})", value)
    missing = [n for n in accepted if parameters[n].default is parameters[n].empty and n not in values]
    if missing:
        raise InvalidValue(name or title, f"must give {', '.join(map(repr, missing))} ({title} needs them)",
                           shown=f"only {sorted(values)}")
    return values


def argument_type(check: Callable, *args, parse: Callable[[str], Any] = int, **kwargs) -> Callable[[str], Any]:
    """An argparse ``type=``: parses the string with ``parse`` and checks it with ``check``, turning either
    failure into argparse's one-line usage error (``argument --steps: must be an int >= 1, got 0``)."""
    import argparse

    def convert(text: str):
        try:
            value = parse(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {'an int' if parse is int else 'a number'}, got {text!r}") from None
        try:
            return check("value", value, *args, **kwargs)
        except InvalidArgument as error:
            raise argparse.ArgumentTypeError(f"{error.requirement}, got {error.shown}") from None

    convert.__name__ = getattr(check, "__name__", "value")
    return convert

