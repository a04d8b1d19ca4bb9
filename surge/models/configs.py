"""Model configs (the dicts ``SurGe.from_config`` takes and ``config.json`` stores).

``surge_config()`` is the paper's model (DINOv2 ViT-L/14 + the full NAD); its arguments swap the
backbone (e.g. ``"dinov2_vits14"`` for a small trainable model with the full NAD), the decoder
(``"ConvStackL"`` for the baseline) or shrink the decoder for tests.
"""

from __future__ import annotations

from typing import Any, Sequence

from .. import validation as check

PAPER_WIDTHS = (1024, 512, 256, 128, 64)


def surge_config(
    backbone: str | dict = "dinov2_vitl14",
    decoder: str = "NAD",
    widths: Sequence[int] = PAPER_WIDTHS,
    depth: int | Sequence[int] = 3,
    intermediate_layers: int | Sequence[int] = 4,
    num_tokens_range: Sequence[int] = (1024, 2802),
    backbone_weights: str | None = None,
    **decoder_options: Any,
) -> dict[str, Any]:
    """Encoder features (``widths[0]`` channels) + UV feed stage 1; UV alone feeds later stages; the
    last stage outputs the 3 point channels. ``backbone_weights``: a local DINOv2 state dict. The other
    arguments are checked where the model is built (``SurGe.from_config``)."""
    check.choice("decoder", decoder, ("NAD", "ConvStackL"))
    widths = check.sequence("widths", widths, check.at_least(1), min_length=1)
    backbone_weights = check.optional(check.string, "backbone_weights", backbone_weights)
    stages = len(widths)
    encoder = {"type": "DINOv2Encoder", "backbone": backbone, "intermediate_layers": intermediate_layers,
               "dim_out": widths[0], "pretrained": backbone_weights is not None}
    if backbone_weights is not None:
        encoder["weights"] = backbone_weights
    head = {"type": decoder, "dim_in": [widths[0] + 2] + [2] * (stages - 1),
            "dim_out": [None] * (stages - 1) + [3], "embed_dim": list(widths), "depth": depth, **decoder_options}
    return {"encoder": encoder, "points_head": head, "remap_output": "exp", "concat_uv": True,
            "num_tokens_range": list(num_tokens_range)}


def tiny_config(decoder: str = "NAD", width: int = 16) -> dict[str, Any]:
    """A few-thousand-parameter model for CPU tests: 2-block ViT, 5 narrow decoder stages, k = 3."""
    check.integer_at_least("width", width, 1)
    backbone = {"embed_dim": 24, "depth": 2, "num_heads": 2, "img_size": 56}
    options = {"head_dim": 4, "kernel_size": 3} if decoder == "NAD" else {}
    return surge_config(backbone=backbone, decoder=decoder, widths=(width, 8, 8, 8, 4), depth=1,
                        intermediate_layers=2, num_tokens_range=(16, 36), **options)
