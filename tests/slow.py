"""Sweeps split between the suites: the first cases run in the quick suite (`make test`), the rest are
marked ``slow`` (`make test-all`, CI)."""

from __future__ import annotations

import pytest


def quick_first(values, count: int, *, several_names: bool = False) -> list:
    """``values`` for ``pytest.mark.parametrize``: the first ``count`` plain, the others marked slow.
    ``several_names``: each value is the tuple of several argnames' values."""
    def slow(value):
        return pytest.param(*(value if several_names else (value,)), marks=pytest.mark.slow)

    return [value if i < count else slow(value) for i, value in enumerate(values)]


# For a test that loops over a list itself (every autotuning tile): "first" takes the list's first
# entry, "rest" (slow) the others; the test slices with ``part(values, which)``.
PARTS = ["first", pytest.param("rest", marks=pytest.mark.slow)]


def part(values, which: str) -> list:
    return list(values)[:1] if which == "first" else list(values)[1:]
