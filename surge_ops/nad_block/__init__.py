from .op import dispatcher, nad_block
from .reference import NADBlockWeights

__all__ = ["nad_block", "NADBlockWeights", "dispatcher"]
