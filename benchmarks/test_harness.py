"""The benchmark harness's own contracts (timing and environment records)."""

from __future__ import annotations

import re

import torch

from benchmarks import harness


def test_the_commit_is_git_heads_unless_the_copy_names_its_own(monkeypatch):
    harness._commit.cache_clear()
    monkeypatch.delenv("SURGE_SOURCE_COMMIT", raising=False)
    try:
        from_git = harness._commit()
        assert from_git is None or re.fullmatch(r"[0-9a-f]{7,}(\+dirty)?", from_git)
        harness._commit.cache_clear()
        monkeypatch.setenv("SURGE_SOURCE_COMMIT", "0123abc")
        assert harness.environment("cpu")["commit"] == "0123abc"
    finally:
        harness._commit.cache_clear()


def test_peak_memory_runs_the_call_off_a_gpu_too():
    """Callers rely on the call's effects (a capture, a compile); off a GPU the peak is NaN."""
    calls = []
    peak = harness.peak_memory_mib(lambda: calls.append(torch.ones(3)), "cpu")
    assert calls and peak != peak
