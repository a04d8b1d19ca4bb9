"""NATTEN <= 0.17's unfused neighborhood-attention ops, which NATTEN 0.20 removed: ``na{1,2,3}d_qk`` (logits,
with the relative positional bias ``rpb``) and ``na{1,2,3}d_av`` (weights times values), heads-first, with
NATTEN 0.17.5's signatures, and NATTEN <= 0.17.4's older names (``natten2dqkrpb``, ``natten2dav``, ...)."""

from .op import (na1d_av, na1d_qk, na2d_av, na2d_qk, na3d_av, na3d_qk, natten1dav, natten1dqk, natten1dqkrpb,
                 natten2dav, natten2dqk, natten2dqkrpb, natten3dav, natten3dqk, natten3dqkrpb)

__all__ = ["na1d_qk", "na1d_av", "na2d_qk", "na2d_av", "na3d_qk", "na3d_av", "natten1dqkrpb", "natten1dqk",
           "natten1dav", "natten2dqkrpb", "natten2dqk", "natten2dav", "natten3dqkrpb", "natten3dqk", "natten3dav"]
