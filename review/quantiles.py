"""Quantiles of a stream in fixed memory: the latency of every exchange of a mission that
runs for days cannot be held to sort, and a quantile within half a percent of an observed
value is all a summary prints."""

from __future__ import annotations

import math
from collections import Counter


class QuantileSketch:
    """Quantiles of positive values in fixed memory: log-spaced buckets of relative width
    ``2 * rel_error`` (a quantile comes back within ``rel_error`` of an observed value)."""

    def __init__(self, rel_error: float = 0.005) -> None:
        self._gamma = math.log1p(2 * rel_error)
        self._buckets: Counter[int] = Counter()
        self._zeros = 0
        self.count = 0
        self.min = math.inf
        self.max = -math.inf

    def add(self, value: float) -> None:
        self.count += 1
        self.min = min(self.min, value)
        self.max = max(self.max, value)
        if value <= 0:
            self._zeros += 1
        else:
            self._buckets[math.floor(math.log(value) / self._gamma)] += 1

    def merge(self, other: QuantileSketch) -> None:
        """Add ``other``'s values (same ``rel_error``)."""
        self._buckets.update(other._buckets)
        self._zeros += other._zeros
        self.count += other.count
        self.min = min(self.min, other.min)
        self.max = max(self.max, other.max)

    def quantile(self, q: float) -> float | None:
        """The ``q`` quantile, interpolated linearly between the two nearest ranks as
        ``numpy.percentile`` does (each rank's value within ``rel_error``)."""
        if self.count == 0:
            return None
        rank = q * (self.count - 1)
        low = self._at_rank(math.floor(rank))
        high = self._at_rank(math.ceil(rank))
        return low + (rank - math.floor(rank)) * (high - low)

    def _at_rank(self, rank: int) -> float:
        seen = self._zeros
        if rank < seen:
            return 0.0
        for key in sorted(self._buckets):
            seen += self._buckets[key]
            if rank < seen:
                mid = math.exp((key + 0.5) * self._gamma)
                return min(max(mid, self.min), self.max)
        return self.max
