from .op import dispatcher, proj_residual_mlp

__all__ = ["proj_residual_mlp", "dispatcher"]
