"""benchmarks/halo_census.py's model of the TMA kernels' schedule, against the kernels themselves (the
scores the interpreted kernels compute, counted per matrix product) and against the windows of the
torch reference."""

from __future__ import annotations

import pytest
import torch

from benchmarks import halo_census
from surge_ops._checks import neighborhood
from surge_ops.na2d import tma_kernels
from surge_ops.na2d import triton as na2d_triton
from tests.seeding import fresh_seed
from tests.surge_ops.triton_bounds import interpreter_builder


def test_the_inverse_windows_are_the_kernels_rule():
    """The first and last query seeing each key, derived from the reference's windows, are the rule
    the dk/dv kernel computes (``_first_query_seeing`` / ``_last_query_seeing``, written out here);
    ``needed`` is k^2 per query."""
    for length, k in ((9, 9), (13, 5), (32, 9), (11, 4)):
        _, first, last = halo_census.axis_windows(length, k)
        for j in range(length):
            assert first[j] == (0 if j - k + 1 <= 0 else j - k + 1 + k // 2)
            assert last[j] == (length - 1 if j >= length - k else min(j + k // 2, length - 1))
    assert halo_census.census("forward", 20, 17, 5, (8, 8, 128)).needed == 20 * 17 * 25


def test_an_interior_tile_at_k9_scores_its_16_by_16_halo():
    """An 8 x 8 tile at k = 9: the halo is 16 x 16, two bands of 128 keys: 256 scores a query, 3.16x the
    81 needed, on a map large enough that the borders barely count."""
    c = halo_census.census("forward", 512, 512, 9, (8, 8, 128))
    assert c.scored / c.tokens == 256 and c.over == pytest.approx(256 / 81)
    assert c.loads_per_token == 4  # every key is in four tiles' halos
    with pytest.raises(ValueError, match="kernel_size"):
        halo_census.census("forward", 8, 8, 9, (8, 8, 128))
    with pytest.raises(ValueError, match="kernel must be"):
        halo_census.census("dk", 16, 16, 9, (8, 8, 128))


@pytest.mark.parametrize("X, Y, k", [(13, 11, 5), (20, 18, 9), (9, 9, 9)], ids=["odd-k5", "k9", "map-the-window"])
def test_the_model_counts_what_the_interpreted_kernels_compute(X, Y, k, monkeypatch):
    """Forward, dq and dk/dv of the TMA main loop under the interpreter (its tiles: forward 8 x 8 with
    128-key bands, backward 64): the score-shaped products they compute sum to the model's count."""
    if interpreter_builder() is None:
        pytest.skip("needs the Triton interpreter")
    products = []
    original = tma_kernels._dot

    def counting_dot(a, b, precision):
        out = original(a, b, precision)
        products.append(tuple(int(getattr(d, "value", d)) for d in out.shape))  # constexpr dims
        return out

    monkeypatch.setattr(tma_kernels, "_dot", counting_dot)
    generator = torch.Generator().manual_seed(fresh_seed(1))
    D = 16
    q, key, v = (torch.randn(1, X, Y, 1, D, generator=generator).to(torch.bfloat16) for _ in range(3))
    nb = neighborhood(k, 1, False, (X, Y))
    out, lse = na2d_triton.forward(q, key, v, nb, D**-0.5, main_loop="tma")
    forward_products, products[:] = list(products), []
    na2d_triton.backward(torch.randn_like(out), q, key, v, out, lse, nb, D**-0.5, main_loop="tma")

    def scores(shapes, tile):
        tx, ty, band = tile[:3]
        m, n = tx * ty, tma_kernels.band_rows(band, ty, k) * tma_kernels.halo_width(ty, k)
        return sum(a * b for a, b in shapes if {a, b} == {m, n})

    fwd_tile, bwd_tile = tma_kernels.INTERPRETER_TILE, tma_kernels.BACKWARD_INTERPRETER_TILE
    assert scores(forward_products, fwd_tile) == halo_census.census("forward", X, Y, k, fwd_tile).scored
    # dq: q k^T and dO v^T per band; dk/dv: k q^T and v dO^T per box
    expected = 2 * (halo_census.census("dq", X, Y, k, bwd_tile).scored
                    + halo_census.census("dkdv", X, Y, k, bwd_tile).scored)
    assert scores(products, bwd_tile) == expected


def test_the_table_covers_every_stage_kernel_and_tile(tmp_path, capsys):
    text = halo_census.main(["--out", str(tmp_path)])
    written = list(tmp_path.glob("halo_census_k9_*.md"))
    assert len(written) == 1 and written[0].read_text() == text
    rows = [line for line in text.splitlines() if line.startswith("| ") and "stage" not in line]
    tiles = sum(len(dict.fromkeys(t[:3] for t in ts)) for ts in halo_census.KERNELS.values())
    assert len(rows) == len(halo_census.NAD_STAGES) * tiles
    with pytest.raises(SystemExit):
        halo_census.main(["--kernel-size", "0"])
    assert "--kernel-size must be at least 1" in capsys.readouterr().err
