"""SurGe's modules: the DINOv2 encoder, the NAD and ConvStack-L decoders, the ablation's other heads
(ConvStack, DPTHead, ViTHead), the full model."""

from .convstack import ConvStackL
from .dpt import DPTHead
from .encoder import DINOv2Encoder, token_grid
from .moge_convstack import ConvStack
from .nad import NAD
from .vit_head import ViTHead
from .surge import CheckpointError, SurGe
from .vit import DinoVisionTransformer, ViTConfig, remap_dinov2_state_dict

__all__ = [
    "SurGe", "NAD", "ConvStackL", "ConvStack", "DPTHead", "ViTHead", "DINOv2Encoder", "DinoVisionTransformer", "ViTConfig",
    "CheckpointError", "remap_dinov2_state_dict", "token_grid",
]
