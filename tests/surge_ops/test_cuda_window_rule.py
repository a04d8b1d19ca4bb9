"""The CUDA kernels' window rule, checked on the host: ``csrc/na2d/window.h`` (the functions the kernels
call, plain integer code) compiled with the host's C++ compiler by ``cuda_window_rule.cpp`` and compared
with the torch reference's rule (:func:`surge_ops.na.reference.axis_window`, NATTEN's) for every axis
length up to 70, every kernel and every stride it allows: each query's window, each key's queries (the
inverse the dk/dv kernels stream), each 8-position tile's key and query spans, and the bounds that size
the kernels' shared memory. A wrong index here would read or write the wrong tokens on the GPU."""

from __future__ import annotations

import pathlib
import shutil
import subprocess

import pytest
import torch

from surge_ops.na.reference import axis_window

ROOT = pathlib.Path(__file__).resolve().parents[2]
DRIVER = pathlib.Path(__file__).with_name("cuda_window_rule.cpp")
COMPILER = shutil.which("c++") or shutil.which("g++") or shutil.which("clang++")
TILE = 8

pytestmark = pytest.mark.skipif(COMPILER is None, reason="needs a host C++ compiler (c++, g++ or clang++)")


def all_axes():
    return [(length, kernel, stride) for length in range(2, 71) for kernel in range(2, min(13, length) + 1)
            for stride in range(1, kernel + 1)]


@pytest.fixture(scope="module")
def kernel_rule(tmp_path_factory) -> dict:
    """{(length, kernel, stride): parsed driver output} for :func:`all_axes`."""
    binary = tmp_path_factory.mktemp("window_rule") / "window_rule"
    subprocess.run([COMPILER, "-std=c++17", "-O1", "-Wall", "-Werror", f"-I{ROOT / 'csrc'}", str(DRIVER), "-o",
                    str(binary)], check=True, capture_output=True, text=True)
    axes = all_axes()
    text = subprocess.run([str(binary)], input="\n".join(" ".join(map(str, a)) for a in axes), check=True,
                          capture_output=True, text=True).stdout
    rule, current = {}, None
    for line in text.splitlines():
        kind, *values = line.split()
        values = list(map(int, values))
        if kind == "axis":
            current = rule[tuple(values)] = {"pos": [], "tile": [], "bounds": None}
        elif kind == "bounds":
            current["bounds"] = values
        else:
            current[kind].append(values)
    assert sorted(rule) == sorted(axes)
    return rule


def reference_axis(length: int, kernel: int, stride: int):
    """(window start per query, the queries that see each key as a [length, length] bool table)."""
    index, valid = axis_window(length, kernel, 1, False, stride=stride)
    assert bool(valid.all())
    sees = torch.zeros(length, length, dtype=torch.bool)
    sees[torch.arange(length)[:, None], index] = True  # sees[query, key]
    return index[:, 0], sees


def test_the_rule_matches_the_reference_on_every_axis(kernel_rule):
    for (length, kernel, stride), rule in kernel_rule.items():
        starts, sees = reference_axis(length, kernel, stride)
        case = f"length {length}, kernel {kernel}, stride {stride}"
        pos = torch.tensor(rule["pos"])
        assert torch.equal(pos[:, 2], starts), case
        first_query, last_query = pos[:, 3], pos[:, 4]
        for key in range(length):
            queries = sees[:, key].nonzero().flatten()
            if len(queries) == 0:  # the kernel's empty range: first > last
                assert first_query[key] > last_query[key], (case, key)
                continue
            # contiguous, and exactly the kernel's range
            assert len(queries) == int(queries[-1] - queries[0]) + 1, (case, key)
            assert (int(first_query[key]), int(last_query[key])) == (int(queries[0]), int(queries[-1])), (case, key)


def test_tile_spans_cover_exactly_what_the_tiles_touch_within_the_bounds(kernel_rule):
    for (length, kernel, stride), rule in kernel_rule.items():
        _, sees = reference_axis(length, kernel, stride)
        max_keys, max_queries = rule["bounds"]
        case = f"length {length}, kernel {kernel}, stride {stride}"
        for first, last, key_first, key_count, query_first, query_count in rule["tile"]:
            assert (first % TILE, last) == (0, min(first + TILE - 1, length - 1)), case
            keys = sees[first:last + 1].any(0).nonzero().flatten()
            assert (key_first, key_count) == (int(keys[0]), int(keys[-1] - keys[0]) + 1), (case, first)
            queries = sees[:, first:last + 1].any(1).nonzero().flatten()
            expected = (int(queries[0]), int(queries[-1] - queries[0]) + 1) if len(queries) else (None, 0)
            assert (query_first if query_count else None, query_count) == expected, (case, first)
            assert key_count <= max_keys and query_count <= max_queries, (case, first)


def test_stride_one_keeps_the_plain_bounds_and_reaches_them(kernel_rule):
    """Stride 1 sizes the staging as the kernels did before stride existed (kTile + kernel - 1 keys,
    kTile + 2 (kernel - 1) queries); some tile needs all of the keys' bound."""
    widest = {}
    for (length, kernel, stride), rule in kernel_rule.items():
        if stride == 1:
            keys, queries = max(t[3] for t in rule["tile"]), max(t[5] for t in rule["tile"])
            old_keys, old_queries = widest.get(kernel, (0, 0))
            widest[kernel] = max(keys, old_keys), max(queries, old_queries)
    for kernel, reached in widest.items():
        assert tuple(kernel_rule[(70, kernel, 1)]["bounds"]) == (TILE + kernel - 1, TILE + 2 * (kernel - 1))
        assert reached[0] == TILE + kernel - 1, (kernel, reached)


def test_stride_one_is_the_plain_rule(kernel_rule):
    """With stride 1 every query leads itself: the kernels' plain path is unchanged."""
    for (length, kernel, stride), rule in kernel_rule.items():
        if stride == 1:
            assert [p[1] for p in rule["pos"]] == list(range(length))
