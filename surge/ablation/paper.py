"""The paper's ablation tables ("Ablation Study"; DINOv2-L, 120k steps at batch 128, the eight
zero-shot benchmarks): AbsRel in %, MAE_normal in degrees, keyed by our row labels.

The report puts a paper value beside ours only where an evaluated data set is one of these (matched
by name, case and punctuation ignored: a MoGe-format folder named ``iBims-1`` or ``ibims1``).
"""

from __future__ import annotations

import re

__all__ = ["PAPER", "paper_value", "canonical_dataset"]

_LOC = ("ETH3D", "iBims-1", "Sintel", "DDAD", "DIODE")
_NORMAL = ("ETH3D", "iBims-1", "GSO", "Sintel", "DIODE")
_GLOB = ("NYUv2", "KITTI", "ETH3D", "iBims-1", "GSO", "Sintel", "DDAD", "DIODE")

# ablation -> metric -> (paper table, data sets, {row label: values})
PAPER: dict[str, dict[str, tuple[str, tuple[str, ...], dict[str, tuple[float, ...]]]]] = {
    "decoder": {
        "abs_rel_loc": ("Table 4", _LOC, {
            "ViT": (4.12, 4.13, 9.29, 7.76, 6.25),
            "DPT head": (3.25, 3.58, 8.42, 6.62, 5.06),
            "ConvStack": (3.04, 3.49, 8.11, 6.55, 4.93),
            "ConvStack-L": (2.94, 3.44, 8.15, 6.43, 4.82),
            "NAD": (2.66, 3.33, 7.66, 6.29, 4.63),
        }),
        "mae_normal": ("Table 5", _NORMAL, {
            "ViT": (23.6, 21.5, 17.0, 32.3, 18.7),
            "DPT head": (20.3, 18.5, 11.6, 28.3, 14.9),
            "ConvStack": (19.5, 17.3, 11.1, 26.9, 13.3),
            "ConvStack-L": (18.8, 16.9, 10.9, 25.4, 12.5),
            "NAD": (18.3, 16.5, 10.5, 24.5, 12.0),
        }),
        "abs_rel_glob": ("Table 6", _GLOB, {
            "ViT": (3.90, 5.65, 3.86, 3.66, 1.32, 17.9, 10.1, 4.80),
            "DPT head": (3.44, 5.08, 3.51, 3.37, 1.14, 18.2, 9.42, 5.02),
            "ConvStack": (3.54, 5.15, 3.53, 3.37, 1.17, 18.1, 9.40, 4.82),
            "ConvStack-L": (3.49, 4.99, 3.65, 3.43, 1.17, 17.9, 9.25, 4.93),
            "NAD": (3.31, 4.80, 3.51, 3.31, 1.11, 17.1, 9.05, 4.88),
        }),
    },
    "loss": {
        "abs_rel_loc": ("Table 7", _LOC, {
            "none": (2.81, 3.40, 7.97, 6.32, 4.66),
            "L_normal": (2.87, 3.42, 7.97, 6.30, 4.63),
            "L_gm": (2.78, 3.35, 7.86, 6.23, 4.59),
            "L_pgm": (2.66, 3.33, 7.66, 6.29, 4.63),
        }),
        "mae_normal": ("Table 8", _NORMAL, {
            "none": (19.8, 17.5, 11.1, 27.4, 13.5),
            "L_normal": (19.1, 17.0, 10.9, 25.8, 12.6),
            "L_gm": (18.4, 16.5, 10.8, 24.8, 11.8),
            "L_pgm": (18.3, 16.5, 10.5, 24.5, 12.0),
        }),
        "abs_rel_glob": ("Table 9", _GLOB, {
            "none": (3.46, 5.10, 3.58, 3.39, 1.11, 17.3, 9.17, 5.16),
            "L_normal": (3.43, 5.01, 3.51, 3.40, 1.11, 18.0, 9.09, 5.14),
            "L_gm": (3.44, 5.00, 3.72, 3.46, 1.17, 17.8, 9.06, 4.96),
            "L_pgm": (3.31, 4.80, 3.51, 3.31, 1.11, 17.1, 9.05, 4.88),
        }),
    },
}

_ALIASES = {"nyu": "nyuv2", "ibims": "ibims1"}


def canonical_dataset(name: str) -> str:
    key = re.sub(r"[^0-9a-z]", "", name.lower())
    return _ALIASES.get(key, key)


def paper_value(ablation: str, metric: str, row: str, dataset: str) -> float | None:
    """The paper's number for a row on a data set (% or degrees), or None where it has none."""
    table = PAPER.get(ablation, {}).get(metric)
    if table is None or row not in table[2]:
        return None
    names = [canonical_dataset(d) for d in table[1]]
    key = canonical_dataset(dataset)
    return table[2][row][names.index(key)] if key in names else None


def paper_table(ablation: str, metric: str) -> str | None:
    table = PAPER.get(ablation, {}).get(metric)
    return None if table is None else f"{table[0]} ({', '.join(table[1])})"
