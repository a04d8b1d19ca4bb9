"""How much work the Hopper main loop's tiles do beyond the neighbourhood: a host-side model of the
TMA kernels' tile and halo schedule (``surge_ops/na2d/tma_kernels.py``), computed without a GPU.

Every query of a k x k neighbourhood needs k^2 scores (81 at k = 9). The TMA kernels compute dense
tiles instead: the forward and the dq kernel score each query tile (TX x TY queries) against whole
bands of its key halo (HR rows of HC columns, HC the halo's width rounded up to a power of two), the
dk/dv kernel each key tile against boxes of the queries that see it. This script walks the same
schedule the kernels walk (the torch reference's windows, the kernels' band and box counts) and reports, for
each NAD stage and each autotuning tile,

* ``scored / query``: scores computed per query (the tensor-core work and the softmax's elementwise
  work), against the k^2 needed: ``over`` is their ratio;
* ``loads / key``: how many times each key (or, for dk/dv, each query) row is fetched by some tile's
  box (L2 traffic; an exact halo, fetched once per tile that needs it).

``tests`` (``benchmarks/test_halo_census.py``) check the model against the kernels themselves: the
scores the interpreted TMA kernels compute, counted per matrix product, equal the model's count.

Examples:
  python benchmarks/halo_census.py                       # the NAD stages at 512 px, k = 9, D = 64
  python benchmarks/halo_census.py --kernel-size 7 --out benchmarks/results
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from surge_ops.na.reference import window_starts  # noqa: E402
from surge_ops.na2d import tma_kernels  # noqa: E402

# (map side, heads) of NAD's stages at 512 px, head dim 64 (tests/surge_ops/kernel_checks.NAD_STAGES)
NAD_STAGES = [(512, 1), (256, 2), (128, 4), (64, 8), (32, 16)]
KERNELS = {"forward": tma_kernels.TILES, "dq": tma_kernels.DQ_TILES, "dkdv": tma_kernels.DKDV_TILES}


def axis_windows(length: int, k: int) -> tuple[list[int], list[int], list[int]]:
    """Along one axis: each query's window start (the torch reference's windows, NATTEN's rule,
    non-causal, no dilation: the TMA kernels' case), and for each key the first and the last query
    whose window holds it."""
    starts = window_starts(length, k, 1, False)[2].tolist()
    first, last = [length] * length, [-1] * length
    for q, start in enumerate(starts):
        for j in range(start, start + k):
            first[j], last[j] = min(first[j], q), max(last[j], q)
    return starts, first, last


@dataclasses.dataclass(frozen=True)
class Census:
    """Totals over one (batch, head) map: scores computed, scores needed, rows fetched by boxes."""

    scored: int
    needed: int
    rows_loaded: int
    tokens: int

    @property
    def over(self) -> float:
        return self.scored / self.needed

    @property
    def loads_per_token(self) -> float:
        return self.rows_loaded / self.tokens


def _steps(start: int, end: int, step: int) -> int:
    """Iterations of ``range(start, end, step)``."""
    return max(0, -(-(end - start) // step))


def census(kernel: str, X: int, Y: int, k: int, tile: tuple) -> Census:
    """The schedule of ``kernel`` ("forward", "dq" or "dkdv") with ``tile`` (an entry of its tile
    list: TX, TY, BAND, ...) on an X x Y map, window k x k."""
    if k > X or k > Y:
        raise ValueError(f"kernel_size {k} must not exceed the map ({X} x {Y})")
    tx, ty, band = tile[:3]
    hc = tma_kernels.halo_width(ty, k)
    hr = tma_kernels.band_rows(band, ty, k)
    m, n = tx * ty, hr * hc
    (starts_x, first_x, last_x), (_, first_y, last_y) = axis_windows(X, k), axis_windows(Y, k)
    if kernel in ("forward", "dq"):
        # a query tile's bands: its halo's rows (the first query's window start to the last one's end)
        # in steps of HR; every tile of a tile row has the same, and the band is HC wide throughout
        bands = sum(_steps(starts_x[x0], starts_x[min(x0 + tx, X) - 1] + k, hr) for x0 in range(0, X, tx))
        boxes = bands * -(-Y // ty)
    elif kernel == "dkdv":
        # a key tile's query boxes along one axis: the queries seeing its first to its last key
        def box_steps(first: list[int], last: list[int], size: int, step: int) -> int:
            return sum(_steps(first[o], last[min(o + size, len(first)) - 1] + 1, step)
                       for o in range(0, len(first), size))

        boxes = box_steps(first_x, last_x, tx, hr) * box_steps(first_y, last_y, ty, hc)
    else:
        raise ValueError(f"kernel must be one of {sorted(KERNELS)}, got {kernel!r}")
    return Census(scored=boxes * m * n, needed=X * Y * k * k, rows_loaded=boxes * n, tokens=X * Y)


def table(k: int, stages=NAD_STAGES) -> list[dict]:
    rows = []
    for side, heads in stages:
        for kernel, tiles in KERNELS.items():
            for tile in dict.fromkeys(t[:3] for t in tiles):  # warps, stages, persistence: the same schedule
                c = census(kernel, side, side, k, tile)
                rows.append({"stage": f"{side}^2 x {heads}", "kernel": kernel, "tile": f"{tile[0]}x{tile[1]}",
                             "band": tile[2], "scored_per_query": c.scored / c.tokens, "needed": k * k,
                             "over": c.over, "loads_per_token": c.loads_per_token})
    return rows


def markdown(rows: list[dict], k: int, command: str) -> str:
    lines = [f"# The TMA main loop's tile and halo schedule (k = {k}, computed: no card)", "",
             f"`{command}`, {datetime.date.today().isoformat()}. Per (batch, head) map; head dim and dtype do not "
             "change these counts.", "",
             "| stage | kernel | tile | band | scored / query | needed | over | loads / key |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['stage']} | {r['kernel']} | {r['tile']} | {r['band']} | {r['scored_per_query']:.1f} | "
                     f"{r['needed']} | {r['over']:.2f}x | {r['loads_per_token']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--kernel-size", type=int, default=9, help="the window, k x k (default 9, NAD's)")
    parser.add_argument("--out", type=pathlib.Path, default=None,
                        help="a folder to write halo_census_k<k>_<date>.md into (default: print only)")
    args = parser.parse_args(argv)
    if args.kernel_size < 1:
        parser.error(f"--kernel-size must be at least 1, got {args.kernel_size}")
    command = "python benchmarks/halo_census.py" + ("" if args.kernel_size == 9 else f" --kernel-size {args.kernel_size}")
    command += "" if args.out is None else f" --out {args.out}"
    text = markdown(table(args.kernel_size), args.kernel_size, command)
    print(text, end="")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        path = args.out / f"halo_census_k{args.kernel_size}_{datetime.date.today().isoformat()}.md"
        path.write_text(text)
        print(f"wrote {path}")
    return text


if __name__ == "__main__":
    main()
