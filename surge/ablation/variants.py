"""What the two ablations compare: variants (a decoder and a surface loss), their model and loss configs.

A *variant* is one model + loss; an *ablation* is a list of rows (a label and a variant) and the row
the paper finds best. NAD with L_pgm (the paper's model) is a row of both ablations and trains once.

Decoder ablation (the paper's Tables 4-6): NAD, ConvStack-L, ConvStack (MoGe-2's), a DPT head and a
ViT head, each with the paper's loss (L_glob + L_loc + 10 L_pgm). Surface-loss ablation (Tables 7-9):
NAD with no surface loss, L_normal (MoGe's), L_gm (log-depth gradient matching) or L_pgm. The paper
does not give the weights of L_normal and L_gm; we use 1 for both (MoGe's weight for its normal
loss), and ``--surface-weight TERM=W`` changes them.

Every decoder is sized from the scale's NAD widths as the paper's heads are from NAD's: ConvStack-L
the same widths and depth; ConvStack MoGe-2's proportions (the first width equal, then half,
blocks (0, 2, 2, 2, 0) + (0, 1, 1, 1, 0)); the DPT head VGGT's (``features`` a quarter of the encoder
width, pyramid widths 1/4, 1/2, 1, 1); the ViT head the encoder width with pi^3's 5 blocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Callable

from .scales import Scale

__all__ = ["Variant", "Row", "Ablation", "VARIANTS", "ABLATIONS", "DECODERS", "SURFACE_TERMS",
           "model_config", "loss_config", "with_surface_weights", "LABEL_TYPES"]

LABEL_TYPES = ("synthetic", "sfm", "lidar")
# surface term -> its weight in the ablation (L_pgm: the paper's 10)
SURFACE_TERMS: dict[str, float] = {"pgm": 10.0, "normal": 1.0, "gm": 1.0}


def _staged_inputs(scale: Scale) -> dict[str, Any]:
    n = len(scale.widths)
    return {"dim_in": [scale.widths[0] + 2] + [2] * (n - 1), "dim_out": [None] * (n - 1) + [3]}


def _nad(scale: Scale) -> dict[str, Any]:
    return {"type": "NAD", **_staged_inputs(scale), "embed_dim": list(scale.widths), "depth": scale.depth,
            "head_dim": scale.head_dim, "kernel_size": scale.kernel_size}


def _convstack_l(scale: Scale) -> dict[str, Any]:
    return {"type": "ConvStackL", **_staged_inputs(scale), "embed_dim": list(scale.widths), "depth": scale.depth}


def _convstack(scale: Scale) -> dict[str, Any]:
    n = len(scale.widths)
    inner = n - 2
    return {"type": "ConvStack", **_staged_inputs(scale),
            "embed_dim": [scale.widths[0]] + [max(1, w // 2) for w in scale.widths[1:]],
            "depth": [0] + [2] * inner + [0], "head_depth": [0] + [1] * inner + [0],
            "upsample_mode": ["conv_transpose"] * inner + ["bilinear"]}


def _dpt(scale: Scale) -> dict[str, Any]:
    w = scale.widths[0]
    return {"type": "DPTHead", "dim_in": w + 2, "features": max(2, w // 4),
            "out_channels": [max(1, w // 4), max(1, w // 2), w, w]}


def _vit(scale: Scale) -> dict[str, Any]:
    w = scale.widths[0]
    return {"type": "ViTHead", "dim_in": w + 2, "embed_dim": w, "depth": scale.vit_head_depth,
            "num_heads": max(1, w // scale.head_dim)}


DECODERS: dict[str, Callable[[Scale], dict[str, Any]]] = {
    "NAD": _nad, "ConvStackL": _convstack_l, "ConvStack": _convstack, "DPTHead": _dpt, "ViTHead": _vit,
}


@dataclass(frozen=True)
class Variant:
    """``key`` names its run folders; ``surface`` is a loss term of ``SURFACE_TERMS`` or None."""

    key: str
    decoder: str
    surface: str | None = "pgm"
    surface_weight: float = SURFACE_TERMS["pgm"]

    def __post_init__(self):
        if self.decoder not in DECODERS:
            raise ValueError(f"variant {self.key!r}: decoder must be one of {sorted(DECODERS)}, got {self.decoder!r}")
        if self.surface is not None and self.surface not in SURFACE_TERMS:
            raise ValueError(f"variant {self.key!r}: surface must be one of {sorted(SURFACE_TERMS)} or None, got {self.surface!r}")


def _variant(key: str, decoder: str, surface: str | None = "pgm") -> Variant:
    return Variant(key, decoder, surface, SURFACE_TERMS[surface] if surface else 0.0)


VARIANTS: dict[str, Variant] = {v.key: v for v in (
    _variant("nad", "NAD"),
    _variant("convstack-l", "ConvStackL"),
    _variant("convstack", "ConvStack"),
    _variant("dpt", "DPTHead"),
    _variant("vit", "ViTHead"),
    _variant("nad-no-surface", "NAD", None),
    _variant("nad-normal", "NAD", "normal"),
    _variant("nad-gm", "NAD", "gm"),
)}


@dataclass(frozen=True)
class Row:
    label: str
    variant: Variant


@dataclass(frozen=True)
class Ablation:
    """``reference``: the row the paper finds best; every other row's gap is measured against it."""

    name: str
    title: str
    row_header: str
    rows: tuple[Row, ...]
    reference: str

    def __post_init__(self):
        labels = [row.label for row in self.rows]
        if len(set(labels)) != len(labels) or self.reference not in labels:
            raise ValueError(f"ablation {self.name!r}: row labels must be unique and include the reference {self.reference!r}, got {labels}")

    def row(self, label: str) -> Row:
        return next(row for row in self.rows if row.label == label)


ABLATIONS: dict[str, Ablation] = {
    "decoder": Ablation(
        "decoder", "Decoder ablation (paper Tables 4-6)", "decoder",
        tuple(Row(label, VARIANTS[key]) for label, key in (
            ("NAD", "nad"), ("ConvStack-L", "convstack-l"), ("ConvStack", "convstack"), ("DPT head", "dpt"), ("ViT", "vit"))),
        reference="NAD"),
    "loss": Ablation(
        "loss", "Surface-loss ablation with NAD (paper Tables 7-9)", "surface loss",
        tuple(Row(label, VARIANTS[key]) for label, key in (
            ("none", "nad-no-surface"), ("L_normal", "nad-normal"), ("L_gm", "nad-gm"), ("L_pgm", "nad"))),
        reference="L_pgm"),
}


def with_surface_weights(ablation: Ablation, weights: dict[str, float]) -> Ablation:
    """The ablation with the weight of each named surface term replaced in every variant that uses it."""
    for term, weight in weights.items():
        if term not in SURFACE_TERMS:
            raise ValueError(f"surface weight for {term!r}: the surface terms are {sorted(SURFACE_TERMS)}")
        if not (weight > 0 and math.isfinite(weight)):
            raise ValueError(f"surface weight {term}={weight!r} must be a finite number > 0 (the 'none' row has no "
                             "surface loss)")
    rows = tuple(
        Row(row.label, replace(row.variant, surface_weight=weights[row.variant.surface]))
        if row.variant.surface in weights else row
        for row in ablation.rows
    )
    return replace(ablation, rows=rows)


def model_config(variant: Variant, scale: Scale) -> dict[str, Any]:
    """The ``SurGe`` constructor arguments (the training config's ``model``)."""
    encoder = {"type": "DINOv2Encoder", "backbone": dict(scale.encoder), "intermediate_layers": scale.intermediate_layers,
               "dim_out": scale.widths[0]}
    return {"encoder": encoder, "points_head": DECODERS[variant.decoder](scale), "remap_output": "exp",
            "concat_uv": True, "num_tokens_range": [scale.num_tokens, scale.num_tokens]}


def loss_config(variant: Variant, scale: Scale) -> dict[str, Any]:
    """The training config's ``loss``: the scale's L_glob and L_loc terms at weight 1 plus the variant's
    surface term, the same for every label type (the ablation changes one thing only)."""
    weights = {name: 1.0 for name in scale.loss_terms}
    if variant.surface is not None:
        weights[variant.surface] = float(variant.surface_weight)
    return {"label_weights": {label: dict(weights) for label in LABEL_TYPES},
            "terms": {name: dict(term) for name, term in scale.loss_terms.items()}}
