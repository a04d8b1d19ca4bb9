"""``surge_ops._reductions``: the backward kernels' bias gradients (``column_sums``, and a conv's
``channel_sums``) and weight gradients (``mm_into``), against float64."""

from __future__ import annotations

import pytest
import torch

from surge_ops import _reductions
from surge_ops._reductions import channel_sums, column_sums, fp32_gemm, gemm_sums, mm_into
from tests.seeding import fresh_seed


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16, torch.float64])
def test_off_the_gpu_it_is_torchs_sum(dtype):
    t = torch.randn(333, 19).to(dtype)
    want = t.sum(0, dtype=torch.promote_types(dtype, torch.float32))
    got = column_sums(t, want.dtype)
    assert not gemm_sums(t, want.dtype)
    assert got.dtype == want.dtype and torch.equal(got, want)


def conv_gradient(shape, layout: str, dtype, device="cpu", generator=None) -> torch.Tensor:
    """A conv output gradient [N, C, H, W] in NCHW (contiguous), channels-last or a strided slice of
    a wider one (neither: torch's own sum)."""
    N, C, H, W = shape
    if layout == "sliced":
        return torch.randn(N, C + 3, H, W, device=device, generator=generator).to(dtype)[:, 1:C + 1]
    t = torch.randn(shape, device=device, generator=generator).to(dtype)
    return t.contiguous(memory_format=torch.channels_last) if layout == "channels-last" else t


LAYOUTS = ["nchw", "channels-last", "sliced"]


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_off_the_gpu_channel_sums_is_torchs_sum(dtype, layout):
    generator = torch.Generator().manual_seed(fresh_seed(3))
    t = conv_gradient((3, 5, 7, 6), layout, dtype, generator=generator)
    got = channel_sums(t, torch.float32)
    assert got.dtype == torch.float32 and got.shape == (5,)
    assert torch.allclose(got.double(), t.double().sum((0, 2, 3)), rtol=1e-6, atol=1e-5)
    assert channel_sums(t[:0], torch.float32).tolist() == [0.0] * 5


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16])
def test_off_the_gpu_mm_into_is_the_product_then_cast(dtype):
    generator = torch.Generator().manual_seed(fresh_seed(1))
    a, b = (torch.randn(*shape, generator=generator).to(dtype) for shape in ((29, 11), (29, 6)))
    got = mm_into(a.T, b, torch.float32)
    assert not fp32_gemm(a.T, b, torch.float32)
    assert got.dtype == torch.float32 and torch.equal(got, (a.T @ b).float())
    assert torch.equal(mm_into(a.T, b, dtype), a.T @ b)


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


@pytest.mark.cuda
@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
@pytest.mark.parametrize("tokens, n, k", [(262144, 192, 64), (16384, 1024, 256), (1000, 37, 2), (1, 8, 8)])
def test_on_the_gpu_mm_into_gives_fp32_products(dtype, tokens, n, k):
    """A weight gradient's form, ``d_out.T @ inputs`` (a transposed operand), and an input gradient's,
    ``d_out @ weight``, at the NAD shapes and odd ones: fp32 out, within fp32 sums of float64."""
    generator = torch.Generator(device="cuda").manual_seed(fresh_seed(2))
    d_out, inputs = (torch.randn(tokens, w, device="cuda", generator=generator).to(dtype) for w in (n, k))
    weight = torch.randn(n, k, device="cuda", generator=generator).to(dtype)
    for a, b in ((d_out.T, inputs), (d_out, weight)):
        assert fp32_gemm(a, b, torch.float32)
        got = mm_into(a, b, torch.float32)
        exact = a.double() @ b.double()
        assert got.dtype == torch.float32 and got.shape == exact.shape
        scale = exact.abs().max().clamp_min(1.0)
        assert float((got.double() - exact).abs().max() / scale) <= 1e-6 * a.shape[1] ** 0.5


@pytest.mark.cuda
@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("shape", [(1, 64, 512, 512), (2, 256, 64, 48), (1, 3, 17, 9), (3, 37, 5, 1)])
def test_on_the_gpu_channel_sums_match_float64(shape, layout):
    """A conv bias's gradient at the decoders' shapes (the 512^2 stage's 64 channels, a batch of two,
    an output head's 3 channels, odd sizes), each layout, bf16 in, fp32 out."""
    generator = torch.Generator(device="cuda").manual_seed(fresh_seed(4))
    t = conv_gradient(shape, layout, torch.bfloat16, "cuda", generator)
    got = channel_sums(t, torch.float32)
    exact = t.double().sum((0, 2, 3))
    terms = t.numel() // shape[1]
    assert got.dtype == torch.float32 and got.shape == (shape[1],)
    assert ((got.double() - exact).abs() <= 1e-5 * exact.abs().clamp_min(1.0) + 1e-6 * terms**0.5).all()
