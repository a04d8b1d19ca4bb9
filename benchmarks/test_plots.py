"""plots.py: one visual channel per row attribute, figures written or skipped."""

from __future__ import annotations

from benchmarks import plots


def rows():
    return [{"backend": backend, "batch": batch, "policy": policy, "size": size, "ratio": 1.0 + 0.1 * size / 256}
            for backend in ("cuda", "triton", "cuda+tail") for batch in (1, 8)
            for policy in ("tf32", "bf16") for size in (256, 512)]


def label(row):
    return f"{row['backend']}, batch {row['batch']}"


def test_each_attribute_drives_one_channel():
    styles = plots.line_styles(rows(), label, color=lambda r: r["backend"], marker=lambda r: r["batch"])
    assert set(styles) == {label(r) for r in rows()}
    by_backend = {}
    for row in rows():
        by_backend.setdefault(row["backend"], set()).add(styles[label(row)]["color"])
    assert all(len(colors) == 1 for colors in by_backend.values())  # one color a backend, whatever the batch
    assert len({next(iter(c)) for c in by_backend.values()}) == 3  # and a different one for each backend
    assert {styles[label(r)]["marker"] for r in rows() if r["batch"] == 1} != \
           {styles[label(r)]["marker"] for r in rows() if r["batch"] == 8}


def test_panels_write_a_figure_or_nothing(tmp_path):
    styles = plots.line_styles(rows(), label, color=lambda r: r["backend"], linestyle=lambda r: r["batch"])
    path = plots.panels(rows(), tmp_path / "ratio.png", panel_key="policy", label=label, x="size", y="ratio",
                        xlabel="side", ylabel="ratio", title="t", log_y=False, reference=1.0, styles=styles)
    assert path.exists() and path.stat().st_size > 1000
    empty = [dict(r, ratio=float("nan")) for r in rows()]
    assert plots.panels(empty, tmp_path / "none.png", panel_key="policy", label=label, x="size", y="ratio",
                        xlabel="side", ylabel="ratio", title="t") is None
    assert not (tmp_path / "none.png").exists()
