"""Plots for benchmark result rows (matplotlib, headless): PNG files beside the result JSON.

Each function takes the rows of a result file and a path, draws one figure and returns the path, or
None when the rows hold nothing to draw (a failed or filtered run), so callers never fail on plotting.
"""

from __future__ import annotations

import math
import pathlib
from collections import defaultdict
from typing import Callable, Iterable, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

Row = dict


def _finite(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0


def _series(rows: Iterable[Row], label: Callable[[Row], str], x: str, y: str) -> dict[str, list[tuple[float, float]]]:
    """label -> sorted (x, y) points of the rows with a finite positive y."""
    series: dict[str, list[tuple[float, float]]] = defaultdict(list)
    for row in rows:
        if _finite(row.get(y)):
            series[label(row)].append((row[x], row[y]))
    return {name: sorted(points) for name, points in series.items()}


def line_styles(rows: Iterable[Row], label: Callable[[Row], str],
                **encodings: Callable[[Row], object]) -> dict[str, dict]:
    """label -> matplotlib line keywords, one visual channel per row attribute, so that many lines stay
    readable: e.g. ``color=backend, linestyle=encoder, marker=batch`` gives every backend one color
    across panels. Values of an attribute take the channel's choices in order of first appearance."""
    choices = {"color": [f"C{i}" for i in range(10)], "linestyle": ["-", "--", ":", "-."],
               "marker": ["o", "s", "^", "D", "v"]}
    seen: dict[str, list] = {channel: [] for channel in encodings}
    styles: dict[str, dict] = {}
    for row in rows:
        style = {}
        for channel, attribute in encodings.items():
            value = attribute(row)
            if value not in seen[channel]:
                seen[channel].append(value)
            options = choices[channel]
            style[channel] = options[seen[channel].index(value) % len(options)]
        styles.setdefault(label(row), style)
    return styles


def panels(
    rows: Sequence[Row],
    path: pathlib.Path,
    *,
    panel_key: str,
    label: Callable[[Row], str],
    x: str,
    y: str,
    xlabel: str,
    ylabel: str,
    title: str,
    log_y: bool = True,
    reference: float | None = None,
    styles: dict[str, dict] | None = None,
) -> pathlib.Path | None:
    """One subplot per value of ``panel_key``, one line per ``label(row)``; ``reference`` draws a dashed level;
    ``styles`` (label -> line keywords, see ``line_styles``) fixes each line's look across panels."""
    groups: dict[str, list[Row]] = defaultdict(list)
    for row in rows:
        groups[str(row.get(panel_key))].append(row)
    drawn = {name: _series(group, label, x, y) for name, group in groups.items()}
    drawn = {name: series for name, series in drawn.items() if series}
    if not drawn:
        return None
    # one look per line across every panel: the given styles, else a color per label
    styles = styles if styles is not None else line_styles(rows, label, color=label)
    fig, axes = plt.subplots(1, len(drawn), figsize=(4.2 * len(drawn), 3.8), sharey=True, squeeze=False)
    for ax, (name, series) in zip(axes[0], drawn.items()):
        for line, points in sorted(series.items()):
            xs, ys = zip(*points)
            ax.plot(xs, ys, label=line, **{"marker": "o", **styles.get(line, {})})
        if reference is not None:
            ax.axhline(reference, color="gray", linestyle="--", linewidth=1)
        ax.set_title(f"{panel_key} {name}")
        ax.set_xlabel(xlabel)
        if log_y:
            ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel(ylabel)
    handles: dict[str, object] = {}  # every panel's lines in one legend (a line may be missing from some panels)
    for ax in axes[0]:
        for handle, name in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(name, handle)
    names = sorted(handles)
    where = dict(loc="upper left", bbox_to_anchor=(1.02, 1.0)) if len(names) > 6 else {}  # beside, hiding no line
    axes[0][-1].legend([handles[n] for n in names], names, fontsize=7, **where)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
