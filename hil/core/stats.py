"""Fixed-memory latency histograms for per-tick timing (lateness, compute per stage).

A run may last weeks at 60 ticks/s, so samples are not kept: each one increments a bucket.
Buckets are 1 us wide up to 1 ms and then grow by 2 % each, so percentiles are exact to 1 us
below 1 ms and within 2 % above. ``record`` is one list append: it runs several times a tick.
"""

from __future__ import annotations

import math
import threading
from typing import Any

import numpy as np

_LINEAR_US = 1000  # 1-us buckets for [0, 1000) us
_GROWTH = 1.02
_LOG_GROWTH = math.log(_GROWTH)
_LOG_BUCKETS = int(math.log(1e9 / _LINEAR_US) / _LOG_GROWTH) + 2  # up to ~1000 s
_BATCH = 4096


class Histogram:
    """Counts of durations in microseconds.

    Samples are buffered and binned in batches with numpy, so ``record`` costs one list append.
    """

    __slots__ = ("_buffer", "_count", "_counts", "_lock", "_max_us", "_total_us")

    def __init__(self) -> None:
        self._lock = threading.Lock()  # readers in other threads (HTTP /metrics) flush too
        self._counts = np.zeros(_LINEAR_US + _LOG_BUCKETS, dtype=np.int64)
        self._buffer: list[float] = []
        self._count = 0
        self._max_us = 0.0
        self._total_us = 0.0

    def record(self, us: float) -> None:
        """Add one sample, us (negative values count as 0)."""
        buffer = self._buffer
        buffer.append(us)
        if len(buffer) >= _BATCH:
            self._flush()

    def _flush(self) -> None:
        if not self._buffer:
            return
        # Swap the buffer rather than clear it, so a sample the recording thread appends meanwhile
        # lands in the new buffer instead of being lost.
        buffer, self._buffer = self._buffer, []
        self.record_many(np.asarray(buffer, dtype=float))

    def record_many(self, values_us: np.ndarray) -> None:
        """Add many samples at once, us (negative values count as 0)."""
        if len(values_us) == 0:
            return
        values = np.maximum(np.asarray(values_us, dtype=float), 0.0)
        index = values.astype(np.int64)
        high = values >= _LINEAR_US
        if high.any():
            log_index = _LINEAR_US + (np.log(values[high] / _LINEAR_US) / _LOG_GROWTH).astype(np.int64)
            index[high] = np.minimum(log_index, len(self._counts) - 1)
        binned = np.bincount(index, minlength=len(self._counts))
        with self._lock:
            self._counts += binned
            self._count += len(values)
            self._max_us = max(self._max_us, float(values.max()))
            self._total_us += float(values.sum())

    @property
    def count(self) -> int:
        self._flush()
        return self._count

    @property
    def max_us(self) -> float:
        self._flush()
        return self._max_us

    @property
    def total_us(self) -> float:
        self._flush()
        return self._total_us

    def percentile(self, p: float) -> float:
        """The ``p``-th percentile (0..100) in us: the upper edge of the bucket that holds it."""
        self._flush()
        if self._count == 0:
            return math.nan
        rank = max(1, math.ceil(self._count * p / 100.0))
        i = int(np.searchsorted(np.cumsum(self._counts), rank))
        edge = float(i + 1) if i < _LINEAR_US else _LINEAR_US * _GROWTH ** (i - _LINEAR_US + 1)
        return min(edge, self._max_us)

    def summary(self) -> dict[str, float]:
        """``{"p50", "p99", "max", "mean"}`` in us (NaN when empty)."""
        if self.count == 0:
            return {"p50": math.nan, "p99": math.nan, "max": math.nan, "mean": math.nan}
        return {
            "p50": round(self.percentile(50), 1),
            "p99": round(self.percentile(99), 1),
            "max": round(self._max_us, 1),
            "mean": round(self._total_us / self._count, 1),
        }

    def cumulative(self, edges_us: tuple[float, ...]) -> tuple[list[int], int, float]:
        """Counts of samples <= each edge (us), the total count and the sum (us): what a Prometheus
        histogram exposes. Bucket resolution is this histogram's (1 us below 1 ms, 2 % above), so
        an edge counts the bucket it falls in. Safe to call from another thread."""
        self._flush()
        with self._lock:
            counts = self._counts.copy()
            total, sum_us = self._count, self._total_us
        cum = np.cumsum(counts)
        out = []
        for edge in edges_us:
            if edge < _LINEAR_US:
                i = max(0, int(edge) - 1)
            else:
                i = min(len(counts) - 1, _LINEAR_US + int(math.log(edge / _LINEAR_US) / _LOG_GROWTH) - 1)
            out.append(int(cum[i]))
        return out, total, sum_us

    def merge(self, other: Histogram) -> None:
        """Add another histogram's counts to this one."""
        self._flush()
        other._flush()
        self._counts += other._counts
        self._count += other._count
        self._max_us = max(self._max_us, other._max_us)
        self._total_us += other._total_us

    def to_dict(self) -> dict[str, Any]:
        return self.summary() | {"count": self.count}
