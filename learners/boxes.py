"""The boxes hidden layer of seed 000 (Michie & Chambers' BOXES, seed 000 Fig. 2).

"The range of each of the raw inputs x_j to the network is found and divided into equal-length
segments. The cross product of all the segments along all the input dimensions defines a set of
boxes." The hidden layer's output b is one-hot, so the layer is represented by the index of the one
box that holds the input; values outside a range fall in its end segment.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


class Boxes:
    """Equal-length segments of each input range, crossed into ``prod(segments)`` boxes.

    Args:
        ranges: ``(lo, hi)`` of each input, in the input's units.
        segments: number of equal-length segments of each input.

    Raises:
        ValueError: if lengths differ, a range is empty, or a segment count is < 1.
    """

    def __init__(self, ranges: Sequence[tuple[float, float]], segments: Sequence[int]) -> None:
        if len(ranges) != len(segments):
            raise ValueError(f"{len(ranges)} ranges but {len(segments)} segment counts")
        for (lo, hi), n in zip(ranges, segments, strict=True):
            if not (np.isfinite(lo) and np.isfinite(hi)):
                raise ValueError(f"range ({lo}, {hi}) must be finite: segments are of equal length")
            if not hi > lo:
                raise ValueError(f"empty range ({lo}, {hi})")
            if n < 1:
                raise ValueError(f"segment count {n} < 1")
        self.ranges = tuple((float(lo), float(hi)) for lo, hi in ranges)
        self.segments = tuple(int(n) for n in segments)
        self.size = int(np.prod(self.segments))
        # Precomputed per-dimension (lo, scale, n, stride) so that index() is a few float ops.
        strides = []
        stride = 1
        for n in reversed(self.segments):
            strides.append(stride)
            stride *= n
        strides.reverse()
        self._dims = tuple(
            (lo, hi, n / (hi - lo), n, s)
            for (lo, hi), n, s in zip(self.ranges, self.segments, strides, strict=True)
        )

    def index(self, x: Sequence[float]) -> int:
        """Index of the box holding ``x`` (row-major over the inputs, first input slowest).

        Values at or beyond a range's ends (including +-inf) fall in its end segments; a NaN
        input falls in segment 0 (callers guard NaN before: the safety supervisor does).

        Raises:
            ValueError: if ``x`` does not have one value per range.
        """
        box = 0
        for (lo, hi, scale, n, stride), value in zip(self._dims, x, strict=True):
            if value > lo:
                # min(): just below hi, rounding can make (value - lo) * scale come out as n.
                box += (min(int((value - lo) * scale), n - 1) if value < hi else n - 1) * stride
        return box

    def segment_of(self, dim: int, value: float) -> int:
        """Segment of ``value`` along input ``dim``."""
        lo, hi, scale, n, _ = self._dims[dim]
        if not value > lo:
            return 0
        return min(int((value - lo) * scale), n - 1) if value < hi else n - 1

    def one_hot(self, x: Sequence[float]) -> np.ndarray:
        """The hidden layer's output b of seed 000 Fig. 2 (float array, one 1.0)."""
        b = np.zeros(self.size)
        b[self.index(x)] = 1.0
        return b
