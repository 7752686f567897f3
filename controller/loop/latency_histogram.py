"""A preallocated, log-binned histogram of durations in microseconds (loop lateness, tick time).

Bin 0 holds [0, lo_us), bins 1..n hold log-spaced intervals of ``bins_per_decade`` per decade
from ``lo_us`` to ``hi_us``, bin n+1 holds [hi_us, inf). Recording one value is a few float
operations and one list store: no allocation that outlives the call, so it can run every tick.
Count, sum, minimum and maximum are exact; percentiles are interpolated inside a bin, so their
relative error is below one bin width (10**(1/bins_per_decade) - 1, 2.3 % at 100 per decade).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["LatencyHistogram"]


class LatencyHistogram:
    """Counts of durations in us on log-spaced bins; see the module docstring."""

    def __init__(self, lo_us: float = 0.1, hi_us: float = 1e7, bins_per_decade: int = 100) -> None:
        lo, hi = float(lo_us), float(hi_us)
        if not (math.isfinite(lo) and lo > 0.0):
            raise ValueError(f"lo_us must be a finite positive number of us, got {lo_us!r}")
        if not (math.isfinite(hi) and hi > lo):
            raise ValueError(f"hi_us must be finite and above lo_us={lo:g}, got {hi_us!r}")
        if isinstance(bins_per_decade, bool) or not isinstance(bins_per_decade, int) \
                or not 1 <= bins_per_decade <= 10_000:
            raise ValueError("bins_per_decade must be an int in [1, 10000], "
                             f"got {bins_per_decade!r}")
        self.lo_us = lo
        self.hi_us = hi
        self.bins_per_decade = bins_per_decade
        self.n_log_bins = math.ceil(math.log10(hi / lo) * bins_per_decade - 1e-9)
        self._log_lo = math.log10(lo)
        self._last = self.n_log_bins + 1
        self._counts = [0] * (self.n_log_bins + 2)
        self.reset()

    def reset(self) -> None:
        """Forget every recorded value (keeps the bins)."""
        for i in range(len(self._counts)):
            self._counts[i] = 0
        self.count = 0
        self.sum_us = 0.0
        self.max_us = 0.0
        self.min_us = math.inf

    def record_us(self, value_us: float) -> None:
        """Add one duration in us; negative values count as 0, NaN as the overflow bin."""
        if value_us < self.lo_us:
            if value_us < 0.0:
                value_us = 0.0
            i = 0
        elif value_us < self.hi_us:
            i = 1 + int((math.log10(value_us) - self._log_lo) * self.bins_per_decade)
            if i > self.n_log_bins:  # rounding just below hi_us
                i = self.n_log_bins
        else:
            i = self._last
        self._counts[i] += 1
        self.count += 1
        self.sum_us += value_us
        if value_us > self.max_us:
            self.max_us = value_us
        if value_us < self.min_us:
            self.min_us = value_us

    def edges_us(self) -> np.ndarray:
        """Bin edges in us, length n_log_bins + 3: 0, lo_us, ..., hi_us, inf."""
        k = np.arange(self.n_log_bins + 1, dtype=float)
        logs = np.minimum(self._log_lo + k / self.bins_per_decade, math.log10(self.hi_us))
        return np.concatenate(([0.0], 10.0 ** logs, [math.inf]))

    def counts(self) -> np.ndarray:
        """A copy of the bin counts (int64), aligned with :meth:`edges_us` intervals."""
        return np.array(self._counts, dtype=np.int64)

    @property
    def mean_us(self) -> float:
        """Mean of the recorded values in us (NaN when empty)."""
        return self.sum_us / self.count if self.count else math.nan

    def percentile(self, p: float) -> float:
        """The ``p``-th percentile (0..100) in us, interpolated inside its bin.

        Clamped to the exact recorded minimum and maximum; raises ValueError when empty.
        """
        q = float(p)
        if not 0.0 <= q <= 100.0:
            raise ValueError(f"percentile p must be in [0, 100], got {p!r}")
        if self.count == 0:
            raise ValueError("percentile of an empty histogram: nothing was recorded")
        counts = self.counts()
        rank = q / 100.0 * self.count
        cum = np.cumsum(counts)
        i = int(np.searchsorted(cum, rank, side="left"))
        i = min(i, len(counts) - 1)
        while counts[i] == 0:  # rank 0 lands before the first occupied bin
            i += 1
        if i == self._last:
            return self.max_us
        edges = self.edges_us()
        lo_edge, hi_edge = edges[i], edges[i + 1]
        below = cum[i] - counts[i]
        frac = (rank - below) / counts[i]
        value = lo_edge + frac * (hi_edge - lo_edge)
        return float(min(max(value, self.min_us), self.max_us))

    def merge(self, other: LatencyHistogram) -> None:
        """Add the counts of ``other`` (same bin layout) to this histogram."""
        if (other.lo_us, other.hi_us, other.bins_per_decade) != \
                (self.lo_us, self.hi_us, self.bins_per_decade):
            raise ValueError("cannot merge histograms with different bin layouts")
        for i, c in enumerate(other._counts):
            self._counts[i] += c
        self.count += other.count
        self.sum_us += other.sum_us
        self.max_us = max(self.max_us, other.max_us)
        self.min_us = min(self.min_us, other.min_us)

    @classmethod
    def from_counts(cls, counts: Sequence[int], *, lo_us: float, hi_us: float,
                    bins_per_decade: int, min_us: float, max_us: float, sum_us: float
                    ) -> LatencyHistogram:
        """A histogram of this layout from bin counts measured elsewhere (e.g. the C loop)."""
        h = cls(lo_us, hi_us, bins_per_decade)
        if len(counts) != len(h._counts):
            raise ValueError(f"expected {len(h._counts)} bin counts for this layout, "
                             f"got {len(counts)}")
        if any(int(c) < 0 for c in counts):
            raise ValueError("bin counts must be >= 0")
        h._counts = [int(c) for c in counts]
        h.count = sum(h._counts)
        h.sum_us = float(sum_us)
        h.max_us = float(max_us) if h.count else 0.0
        h.min_us = float(min_us) if h.count else math.inf
        return h

    def summary(self) -> dict[str, Any]:
        """Count, mean, p50, p99, p99.9 and max in us (None where empty)."""
        if self.count == 0:
            return {"count": 0, "mean_us": None, "p50_us": None, "p99_us": None,
                    "p999_us": None, "max_us": None}
        return {"count": self.count, "mean_us": self.mean_us, "p50_us": self.percentile(50),
                "p99_us": self.percentile(99), "p999_us": self.percentile(99.9),
                "max_us": self.max_us}
