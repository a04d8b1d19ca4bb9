"""``surge_ops._reductions.column_sums``: the backward kernels' bias gradients, against float64."""

from __future__ import annotations

import pytest
import torch

from surge_ops import _reductions
from surge_ops._reductions import column_sums, gemm_sums


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16, torch.float64])
def test_off_the_gpu_it_is_torchs_sum(dtype):
    t = torch.randn(333, 19).to(dtype)
    want = t.sum(0, dtype=torch.promote_types(dtype, torch.float32))
    got = column_sums(t, want.dtype)
    assert not gemm_sums(t, want.dtype)
    assert got.dtype == want.dtype and torch.equal(got, want)


def test_the_ones_row_grows_and_serves_every_mode(monkeypatch):
    """Made inside inference mode, the cached row is still an ordinary tensor; a longer request grows it;
    each request gets a view of exactly its length."""
    monkeypatch.setattr(_reductions, "_ones", {})
    like = torch.empty(0, dtype=torch.bfloat16)
    with torch.inference_mode():
        short = _reductions._ones_row(like, 10)
    assert short.shape == (1, 10) and not short.is_inference() and bool((short == 1).all())
    longer = _reductions._ones_row(like, 50)
    assert longer.shape == (1, 50) and bool((longer == 1).all())
    (cached,) = _reductions._ones.values()
    assert cached.shape[1] >= 50
    assert _reductions._ones_row(like, 7).data_ptr() == cached.data_ptr()  # no new row for a shorter sum


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
@pytest.mark.parametrize("rows, cols, row_stride", [(262144, 192, 192), (65536, 512, 512), (1000, 37, 37),
                                                     (4097, 64, 96), (1, 8, 8)])
def test_on_the_gpu_the_gemm_form_matches_float64(dtype, rows, cols, row_stride):
    """The GEMM form at the NAD stages' shapes and odd ones (a column count that is no multiple of 8,
    rows that are a slice of wider ones, a single row), fp32 out, within fp32 rounding of float64."""
    wide = torch.randn(rows, row_stride, device="cuda").to(dtype)
    t = wide[:, :cols]
    assert gemm_sums(t, torch.float32)
    got = column_sums(t, torch.float32)
    exact = t.double().sum(0)
    assert got.dtype == torch.float32 and got.shape == (cols,)
    assert ((got.double() - exact).abs() <= 1e-5 * exact.abs().clamp_min(1.0) + 1e-6 * rows**0.5).all()


@pytest.mark.cuda
def test_a_captured_sum_replays_on_new_data(monkeypatch):
    """Inside a CUDA graph capture the row is not cached when it is made there; a replay sums the
    static input's new values."""
    monkeypatch.setattr(_reductions, "_ones", {})
    t = torch.randn(3000, 64, device="cuda").to(torch.bfloat16)
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.stream(stream), torch.cuda.graph(graph, stream=stream):
        out = column_sums(t, torch.float32)
    assert not _reductions._ones  # made during the capture: the graph's, not kept
    t.copy_(torch.randn_like(t, dtype=torch.float32).to(torch.bfloat16))
    graph.replay()
    torch.cuda.synchronize()
    exact = t.double().sum(0)
    assert ((out.double() - exact).abs() <= 1e-5 * exact.abs().clamp_min(1.0) + 1e-4).all()
