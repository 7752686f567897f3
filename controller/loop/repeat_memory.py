"""Iterative learning of a repeating correction: the memory of the closed-loop corrector.

The trajectory repeats every ``period_s``; an error that the plant makes at the same point of
every loop (a friction reversal at a corner, the pulley load's pull that changes along the
path) returns every loop, and feedback only acts after it has appeared. :class:`RepeatMemory`
keeps a correction per phase bin (``bins`` per loop, per antagonistic pair, mm of cable) and
plays it back as a feed-forward. During a loop it records, per bin, what the caller learns
from (the corrector: its integral's output plus the mapped error, so what the feedback had to
add and what it still missed), each tick's value into the bin of t - ``lead_s`` (the delay from
the command to the filtered tip: tracker latency, the frame period, the drives), and

    next[b] = clip(play[b] + Q(mean of the values recorded into bin b)),

with Q a three-bin smoothing [w, 1 - 2 w, w] (``smooth`` = w), so the profile stays smooth and
the learning does not amplify what the loop cannot follow. At the start of the next loop
``next`` becomes the played memory (:meth:`advance` reports it, so the caller can take the
learned part out of its integral and keep its output continuous).

Per tick: one interpolation and one accumulation with Python floats; nothing is allocated.
"""

from __future__ import annotations

import math

__all__ = ["RepeatMemory", "RepeatMemoryError"]


class RepeatMemoryError(ValueError):
    """A bad argument to the memory."""


class RepeatMemory:
    """Per-phase correction (pair space, mm) of a trajectory that repeats every ``period_s``.

    ``bins``: phase bins per loop; ``lead_s``: a value recorded at time t is learned into the
    bin of t - lead_s (s); ``smooth``: the neighbours' weight w of the three-bin smoothing
    (0..1/3); ``limit_mm``: the largest learned correction per tendon (mm).
    """

    def __init__(self, period_s: float, bins: int, lead_s: float, smooth: float,
                 limit_mm: float) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise RepeatMemoryError(f"period_s = {period_s!r}: must be a positive number")
        if not (isinstance(bins, int) and bins >= 3):
            raise RepeatMemoryError(f"bins = {bins!r}: must be an integer >= 3")
        if not (math.isfinite(lead_s) and 0 <= lead_s < period_s):
            raise RepeatMemoryError(f"lead_s = {lead_s!r}: must be in [0, period_s)")
        if not (math.isfinite(smooth) and 0 <= smooth <= 1 / 3):
            raise RepeatMemoryError(f"smooth = {smooth!r}: must be in [0, 1/3]")
        if not (math.isfinite(limit_mm) and limit_mm >= 0):
            raise RepeatMemoryError(f"limit_mm = {limit_mm!r}: must be a number >= 0")
        self.period_s = float(period_s)
        self.bins = bins
        self.bin_s = self.period_s / bins
        self.lead_s = float(lead_s)
        self.smooth = float(smooth)
        self.limit_mm = float(limit_mm)
        self.updates = 0  # bins learned so far
        self.loops = 0  # memories adopted so far
        self.reset()

    def reset(self) -> None:
        """Forget everything learned."""
        n = self.bins
        self._play = [[0.0] * n, [0.0] * n]  # played correction per pair, per bin (mm)
        self._next = [[0.0] * n, [0.0] * n]  # what the next loop will play
        self._sum = [[0.0] * n, [0.0] * n]  # this loop's recorded values per bin (sum, mm)
        self._count = [0] * n
        self._bin = -1  # bin the last recorded tick went into (-1: none yet)
        self._loop = -1  # loop index of the last advance()

    def advance(self, t_s: float) -> bool:
        """Trajectory time ``t_s`` (s) has come: at the first tick of a new loop the learned
        memory becomes the played one (returns True then)."""
        k = int(t_s // self.period_s)
        if k == self._loop:
            return False
        first = self._loop < 0
        self._loop = k
        if first:
            return False
        n = self.bins
        for j in (0, 1):
            # the learned memory plays (item by item: a slice assignment allocates);
            # bins not learned next loop keep what plays now
            play, nxt = self._play[j], self._next[j]
            for i in range(n):
                play[i] = nxt[i]
        self.loops += 1
        return True

    def value(self, t_s: float, j: int) -> float:
        """The played correction of pair ``j`` (0 or 1) at trajectory time ``t_s`` (s), linear
        between bin centres (circular)."""
        x = (t_s % self.period_s) / self.bin_s - 0.5
        i = math.floor(x)
        f = x - i
        m = self._play[j]
        n = self.bins
        return (1.0 - f) * m[i % n] + f * m[(i + 1) % n]

    def learn(self, t_s: float, x0: float, x1: float) -> None:
        """Record this tick's values (mm per pair) seen at trajectory time ``t_s`` (s)."""
        ta = t_s - self.lead_s
        if ta < 0.0:  # caused before the trajectory started (the approach): not repeating
            return
        b = int((ta % self.period_s) / self.bin_s) % self.bins
        if b != self._bin:
            if self._bin >= 0:
                self._close(self._bin)
            self._bin = b
            self._sum[0][b] = self._sum[1][b] = 0.0
            self._count[b] = 0
        self._sum[0][b] += x0
        self._sum[1][b] += x1
        self._count[b] += 1

    def pause(self) -> None:
        """The feedback stops (tracker lost, learning mode): the bin being filled is dropped, so
        a gap is not learned as part of the error."""
        if self._bin >= 0:
            self._count[self._bin] = 0
        self._bin = -1

    # ------------------------------------------------------------------ parts

    def _close(self, b: int) -> None:
        """Bin ``b`` is complete: learn its predecessor, whose neighbours are now both in."""
        n = self.bins
        a = (b - 1) % n
        if self._count[a] == 0:
            return
        z = (b - 2) % n
        w = self.smooth
        lim = self.limit_mm
        for j in (0, 1):
            mean_a = self._sum[j][a] / self._count[a]
            mean_b = self._sum[j][b] / self._count[b] if self._count[b] else mean_a
            mean_z = self._sum[j][z] / self._count[z] if self._count[z] else mean_a
            m = self._play[j][a] + (1.0 - 2.0 * w) * mean_a + w * (mean_b + mean_z)
            self._next[j][a] = min(max(m, -lim), lim)
        self.updates += 1
