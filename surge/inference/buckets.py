"""Token-grid buckets: photos of many sizes share a few grids, so CUDA graphs are captured a few times.

The released model sizes its token grid from the image's aspect ratio ``ar = W / H`` and the token
budget ``n``: ``rows = int(sqrt(n / ar))``, ``cols = int(sqrt(n * ar))``. Every image of one aspect
ratio already gets one grid whatever its resolution, because the encoder resamples the image to the
grid. Bucketing snaps ``ar`` to the nearest of :data:`BUCKETS_PER_OCTAVE` ratios per octave
(``2^(k / 16)``) first, so the encoder sees the image resampled with at most ``2^(1/32) - 1 = 2.2 %``
of stretch between its axes. The grid's own ``int()`` rounding already moves its aspect ratio by up
to ``1 / rows`` (3.7 % at 1024 tokens). The decoder still gets the image's own aspect ratio in its
UV channels, and its output is resized back to the image, so intrinsics and points are the image's.
"""

from __future__ import annotations

import math

BUCKETS_PER_OCTAVE = 16


def bucket_aspect_ratio(aspect_ratio: float, per_octave: int = BUCKETS_PER_OCTAVE) -> float:
    """The nearest ``2^(k / per_octave)`` to ``aspect_ratio`` (in log space)."""
    if not (math.isfinite(aspect_ratio) and aspect_ratio > 0):
        raise ValueError(f"aspect_ratio must be a positive finite number, got {aspect_ratio!r}")
    return 2.0 ** (round(math.log2(aspect_ratio) * per_octave) / per_octave)


def grid_aspect_ratio(aspect_ratio: float, bucketed: bool) -> float:
    """The aspect ratio the token grid is sized for: the image's, or its bucket's."""
    return bucket_aspect_ratio(aspect_ratio) if bucketed else aspect_ratio
