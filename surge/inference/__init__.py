"""What ``SurGe.infer`` needs beyond the model: argument checks, decoder precision policies, token-grid
buckets and the cache of captured CUDA graphs."""

from .buckets import BUCKETS_PER_OCTAVE, bucket_aspect_ratio
from .graphs import GraphCache, capture_cuda_graph, capture_eagerly, graph_key
from .precision import DECODER_PRECISIONS, DEFAULT_DECODER_PRECISION, DecoderPrecision, decoder_precision

__all__ = [
    "BUCKETS_PER_OCTAVE", "bucket_aspect_ratio", "GraphCache", "capture_cuda_graph", "capture_eagerly", "graph_key",
    "DECODER_PRECISIONS", "DEFAULT_DECODER_PRECISION", "DecoderPrecision", "decoder_precision",
]
