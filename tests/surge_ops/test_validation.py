"""The shared argument checkers: what each accepts, what it returns, and errors that name the argument,
show the value and say what is allowed."""

import argparse
import math
import pickle

import numpy as np
import pytest
import torch

import surge.validation
from surge_ops import _validation as v

INF, NAN = math.inf, math.nan

ACCEPTED = [
    (v.real, (3,), 3.0),
    (v.real, (np.float32(0.5),), 0.5),
    (v.real, (INF,), INF, {"finite": False}),
    (v.positive, (1e-30,), 1e-30),
    (v.positive, (np.int64(2),), 2.0),
    (v.non_negative, (0,), 0.0),
    (v.in_range, (0.0, 0, 1), 0.0),
    (v.in_range, (1.0, 0, 1), 1.0),
    (v.in_range, (INF, 1, INF), INF),
    (v.in_range, (0.5, 0, 1), 0.5, {"inclusive": False}),
    (v.integer, (np.int32(-4),), -4),
    (v.integer_at_least, (5, 5), 5),
    (v.boolean, (False,), False),
    (v.boolean, (np.bool_(True),), True),
    (v.choice, ("b", ("a", "b")), "b"),
    (v.choice, (None, ("a", None)), None),
    (v.choice, (2, (1, 2)), 2),
    (v.string, ("x",), "x"),
    (v.optional, (v.positive, None), None),
    (v.optional, (v.positive, 2), 2.0),
    (v.sequence, ([1, 2],), (1, 2)),
    (v.sequence, ((1, 2), v.positive), (1.0, 2.0), {"length": 2}),
    (v.mapping, ({"a": 1},), {"a": 1}),
    (v.interval, ([1, 1], v.integer), (1, 1)),
]


@pytest.mark.parametrize("case", ACCEPTED, ids=lambda c: f"{c[0].__name__}{c[1]!r}")
def test_accepted_values_come_back_normalised(case):
    check, args, expected, *kwargs = case
    if check is v.optional:
        result = check(args[0], "x", *args[1:], **(kwargs[0] if kwargs else {}))
    else:
        result = check("x", *args, **(kwargs[0] if kwargs else {}))
    assert result == expected and type(result) is type(expected)


REFUSED = [
    # (checker, args, kwargs, error class, what the message says is allowed)
    (v.real, ("1",), {}, v.InvalidType, "must be a number"),
    (v.real, (True,), {}, v.InvalidType, "must be a number"),
    (v.real, (NAN,), {}, v.InvalidValue, "must be a finite number"),
    (v.real, (torch.tensor(1.0),), {}, v.InvalidType, "must be a number"),
    (v.positive, (0,), {}, v.InvalidValue, "must be a finite number > 0"),
    (v.positive, (-1e-3,), {}, v.InvalidValue, "> 0"),
    (v.positive, (NAN,), {}, v.InvalidValue, "> 0"),
    (v.positive, (INF,), {}, v.InvalidValue, "> 0"),
    (v.non_negative, (-1,), {}, v.InvalidValue, ">= 0"),
    (v.in_range, (1.5, 0, 1), {}, v.InvalidValue, r"in \[0, 1\]"),
    (v.in_range, (1, 0, 1), {"inclusive": (True, False)}, v.InvalidValue, r"in \[0, 1\)"),
    (v.in_range, (0, 0, 180), {"inclusive": False}, v.InvalidValue, r"in \(0, 180\)"),
    (v.in_range, (NAN, 0, 1), {}, v.InvalidValue, "in"),
    (v.in_range, (INF, 0, 1), {}, v.InvalidValue, "in"),
    (v.integer, (3.0,), {}, v.InvalidType, "must be an int"),
    (v.integer, (False,), {}, v.InvalidType, "must be an int"),
    (v.integer_at_least, (0, 1), {}, v.InvalidValue, "must be an int >= 1"),
    (v.integer_at_least, (-5, 0), {}, v.InvalidValue, ">= 0"),
    (v.boolean, ("no",), {}, v.InvalidType, "must be a bool"),
    (v.boolean, (0,), {}, v.InvalidType, "must be a bool"),
    (v.choice, ("c", ("a", "b")), {}, v.InvalidValue, "must be one of 'a', 'b'"),
    (v.choice, (1, (True, False)), {}, v.InvalidValue, "one of True, False"),
    (v.choice, (True, (1, 0)), {}, v.InvalidValue, "one of 1, 0"),
    (v.choice, ([1], ([1],)), {}, v.InvalidValue, "one of"),
    (v.string, (3,), {}, v.InvalidType, "must be a string"),
    (v.string, ("",), {}, v.InvalidValue, "non-empty"),
    (v.sequence, ("ab",), {}, v.InvalidType, "must be a list"),
    (v.sequence, ([1],), {"length": 2}, v.InvalidValue, "must have 2 entries"),
    (v.sequence, ([],), {"min_length": 1}, v.InvalidValue, "at least 1 entry"),
    (v.mapping, ([("a", 1)],), {}, v.InvalidType, "must be a mapping"),
    (v.interval, ([2, 1], v.integer), {}, v.InvalidValue, "low <= high"),
    (v.interval, ("ab", v.integer), {}, v.InvalidType, "must be a list"),
]


@pytest.mark.parametrize("case", REFUSED, ids=lambda c: f"{c[0].__name__}{c[1]!r}{c[2] or ''}")
def test_refused_values_name_the_argument_the_value_and_what_is_allowed(case):
    check, args, kwargs, error, allowed = case
    with pytest.raises(error, match=allowed) as caught:
        check("my_arg", *args, **kwargs)
    message = str(caught.value)
    assert message.startswith("my_arg ") and ", got " in message
    assert isinstance(caught.value, v.InvalidArgument)
    assert isinstance(caught.value, ValueError if error is v.InvalidValue else TypeError)


def test_sequence_items_are_checked_under_their_index():
    with pytest.raises(v.InvalidValue, match=r"^sizes\[1\] must be an int >= 1, got 0$"):
        v.sequence("sizes", [3, 0], lambda name, item: v.integer_at_least(name, item, 1))


def test_within_prefixes_the_name_and_keeps_the_class():
    error = v.InvalidValue("depth", "must be an int >= 1", 0).within("model.points_head")
    assert str(error) == "model.points_head.depth must be an int >= 1, got 0" and isinstance(error, ValueError)
    indexed = v.InvalidType("[2].weight", "must be a number", "x").within("data.sources")
    assert str(indexed) == "data.sources[2].weight must be a number, got 'x'"


def test_errors_survive_pickling():
    error = v.InvalidType("eps", "must be a number", "small")
    copy = pickle.loads(pickle.dumps(error))
    assert type(copy) is v.InvalidType and str(copy) == str(error) and copy.name == "eps"


def test_values_are_shown_short():
    assert v.show(torch.zeros(2, 3)) == "Tensor of shape (2, 3) and dtype torch.float32"
    assert v.show(np.zeros(4, dtype=np.uint8)) == "ndarray of shape (4,) and dtype uint8"
    assert len(v.show("x" * 500)) == 80


def test_argument_type_gives_argparse_one_line_errors(capsys):
    parser = argparse.ArgumentParser(prog="prog")
    parser.add_argument("--steps", type=v.argument_type(v.integer_at_least, 1))
    parser.add_argument("--lr", type=v.argument_type(v.positive, parse=float))
    assert parser.parse_args(["--steps", "7", "--lr", "1e-3"]) == argparse.Namespace(steps=7, lr=1e-3)
    for argv, message in ((["--steps", "0"], "argument --steps: must be an int >= 1, got 0"),
                          (["--steps", "two"], "argument --steps: must be an int, got 'two'"),
                          (["--lr", "-1"], "argument --lr: must be a finite number > 0, got -1.0"),
                          (["--lr", "nan"], "argument --lr: must be a finite number > 0, got nan")):
        with pytest.raises(SystemExit) as exit_info:
            parser.parse_args(argv)
        assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_surge_validation_is_the_same_module():
    assert surge.validation.positive is v.positive and surge.validation.InvalidArgument is v.InvalidArgument
    assert set(surge.validation.__all__) == set(v.__all__)


def test_checks_trace_under_torch_compile_with_symbolic_numbers():
    """The ops check their scalars on every call, compiled too: with dynamic=True torch.compile passes
    floats and ints as symbols, and the checks must not break the graph."""

    def scaled(x, eps, k):
        return x * v.positive("eps", eps) * v.in_range("eps", eps, 0, 1) * v.integer_at_least("k", k, 1)

    compiled = torch.compile(scaled, fullgraph=True, dynamic=True, backend="eager")
    for eps, k in ((0.5, 2), (0.25, 3)):
        torch.testing.assert_close(compiled(torch.ones(3), eps, k), torch.full((3,), eps * eps * k))
    # A bad value is still refused: dynamo cannot trace the message of a symbolic float, so it runs
    # that frame eagerly and the checker's own error comes out (under fullgraph=True, dynamo's error).
    with pytest.raises(v.InvalidValue, match="eps must be a finite number > 0, got -0.5"):
        torch.compile(scaled, dynamic=True, backend="eager")(torch.ones(3), -0.5, 2)
