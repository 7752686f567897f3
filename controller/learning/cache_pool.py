"""Data cache pool of the online-learning framework (Duan et al. 2025, sec. 2.3, Fig. 5).

The pool holds input-output pairs of the inverse model: the filtered measured tip (x, y, z) in
mm, frame B, and the cable lengths l_i in mm, l_i = s - (p_i - zero_i), with p_i a module
position (mm, + = pulled in) and zero_i its value at the straight pose. The positions are the
ones the loop pushes every tick (:meth:`CachePool.push_positions`), per
``learning.pair_lengths``: the setpoints it sent (``command``, the paper's "tendon
displacements d (output of the CCMINN module)") or the drives' encoders (``encoder``). Both
halves of a pair refer to the same instant: the tip estimate refers to the tracker frame's time
(``TipFilter.fused_time_s``), so the positions are taken at that time by linear interpolation
in a short ring of timestamped samples.

Why commands by default: the tip follows a setpoint a few ticks late (the drives' lag). Paired
with the encoders, the model learns the static map, and the tip then trails the path by that
lag (measured in the suite: 0.2-0.5 mm along the path, most of the open-loop error). Paired
with the setpoints that were sent, a pair says which command puts the tip there at that
instant, lag included, and the fixed point of the learning is the tip on the path.

A pair is recorded only in LEARNING mode, and only while the pool is not full; when it is full
the learner takes :meth:`CachePool.snapshot` (copies) and the loop calls :meth:`CachePool.clear`.
Pairs that cannot be aligned (the time lies before the oldest position sample kept, or more than
``MAX_HOLD_NEWEST_S`` after the newest) are refused and counted. Preallocated arrays; recording
and pushing do not allocate.
"""

from __future__ import annotations

import math

import numpy as np

from controller.modes import Mode
from controller.rig_config import RigConfig

__all__ = [
    "MAX_HOLD_NEWEST_S",
    "POSITION_RING_SIZE",
    "CachePool",
    "CachePoolError",
    "PositionRing",
]

POSITION_RING_SIZE = 256  # samples: 0.5 s at 500 Hz, ten times the tracker latency plus a frame
MAX_HOLD_NEWEST_S = 0.01  # a time this little past the newest sample takes the newest sample


class CachePoolError(ValueError):
    """A bad argument to the cache pool or the encoder ring."""


class PositionRing:
    """Timestamped module positions (4,) mm, newest last, fixed size."""

    def __init__(self, size: int = POSITION_RING_SIZE) -> None:
        if isinstance(size, bool) or not isinstance(size, int) or size < 2:
            raise CachePoolError(f"ring size = {size!r}: expected a whole number >= 2")
        self.size = size
        self._t = np.full(size, -math.inf)
        self._p = np.zeros((size, 4))
        self._n = 0  # samples pushed in total
        self.out_of_order = 0  # pushes refused because time went back

    def clear(self) -> None:
        """Forget every sample."""
        self._n = 0

    @property
    def count(self) -> int:
        """Samples held (at most ``size``)."""
        return min(self._n, self.size)

    def push(self, t_s: float, p_mm: np.ndarray) -> bool:
        """Add positions ``p_mm`` (4,) sampled at ``t_s`` (s); refused when t_s is not later
        than the newest sample."""
        if self._n and not t_s > self._t.item((self._n - 1) % self.size):
            self.out_of_order += 1
            return False
        i = self._n % self.size
        self._t[i] = t_s
        p = self._p
        p[i, 0] = p_mm.item(0)
        p[i, 1] = p_mm.item(1)
        p[i, 2] = p_mm.item(2)
        p[i, 3] = p_mm.item(3)
        self._n += 1
        return True

    def at(self, t_s: float, out: np.ndarray, hold_newest_s: float = MAX_HOLD_NEWEST_S) -> bool:
        """Positions at ``t_s`` into ``out`` (4,), linearly interpolated; False (``out``
        untouched) when t_s is outside the samples held."""
        n = self.count
        if n == 0:
            return False
        size, t, p = self.size, self._t, self._p
        newest = (self._n - 1) % size
        t_new = t.item(newest)
        if t_s >= t_new:
            if t_s - t_new > hold_newest_s:
                return False
            out[0], out[1] = p.item((newest, 0)), p.item((newest, 1))
            out[2], out[3] = p.item((newest, 2)), p.item((newest, 3))
            return True
        # walk back from the newest to the first sample at or before t_s (no range(): an
        # iterator object per call; loops are unrolled for the same reason)
        i_hi = newest
        left = n - 1
        while left > 0:
            i_lo = (i_hi - 1) % size
            t_lo = t.item(i_lo)
            if t_lo <= t_s:
                w = (t_s - t_lo) / (t.item(i_hi) - t_lo)
                a0, a1, a2, a3 = (p.item((i_lo, 0)), p.item((i_lo, 1)), p.item((i_lo, 2)),
                                  p.item((i_lo, 3)))
                out[0] = a0 + w * (p.item((i_hi, 0)) - a0)
                out[1] = a1 + w * (p.item((i_hi, 1)) - a1)
                out[2] = a2 + w * (p.item((i_hi, 2)) - a2)
                out[3] = a3 + w * (p.item((i_hi, 3)) - a3)
                return True
            i_hi = i_lo
            left -= 1
        return False


class CachePool:
    """Fixed-capacity pool of time-aligned (tip (3,), cable lengths (4,)) pairs, mm, each with
    the target (x, y) in force when it was recorded (where the robot was sent: a stream's
    learner checks candidates there, ``online_training.tip_region``).

    ``length_mm``: robot length s; ``zero_mm`` (4,): module positions at the straight pose
    (the homing result; zero by default).
    """

    def __init__(self, capacity: int, length_mm: float, zero_mm: np.ndarray | None = None,
                 ring_size: int = POSITION_RING_SIZE) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise CachePoolError(f"capacity = {capacity!r}: expected a whole number >= 1")
        if not (isinstance(length_mm, (int, float)) and math.isfinite(length_mm)
                and length_mm > 0):
            raise CachePoolError(f"length_mm = {length_mm!r}: must be a positive number")
        zero = np.zeros(4) if zero_mm is None else np.array(zero_mm, dtype=float).reshape(-1)
        if zero.shape != (4,) or not np.all(np.isfinite(zero)):
            raise CachePoolError(f"zero_mm must be 4 finite positions in mm, got {zero_mm!r}")
        self.capacity = capacity
        self.length_mm = float(length_mm)
        self.zero_mm = zero
        self.positions = PositionRing(ring_size)
        self._tips = np.zeros((capacity, 3))
        self._lengths = np.zeros((capacity, 4))
        self._targets = np.zeros((capacity, 2))
        self._times = np.zeros(capacity)
        self._pos = np.empty(4)
        self._n = 0
        self.recorded = 0  # pairs recorded since creation
        self.skipped_mode = 0  # record() calls outside LEARNING mode
        self.skipped_full = 0  # refused because the pool was full
        self.unaligned = 0  # refused: no encoder samples around the tip's time
        self.non_finite = 0  # refused: tip not finite

    @classmethod
    def from_rig(cls, rig: RigConfig, zero_mm: np.ndarray | None = None) -> CachePool:
        """A pool of ``learning.pool_capacity`` pairs for the rig's robot length."""
        return cls(rig.learning.pool_capacity, rig.robot.length_mm, zero_mm)

    @property
    def count(self) -> int:
        """Pairs held."""
        return self._n

    @property
    def full(self) -> bool:
        """True when the pool holds ``capacity`` pairs."""
        return self._n >= self.capacity

    def push_positions(self, t_s: float, p_mm: np.ndarray) -> bool:
        """Give the module positions (4,) mm of time ``t_s`` (s), encoders or setpoints sent
        (``learning.pair_lengths``); every tick."""
        return self.positions.push(t_s, p_mm)

    def record(self, t_s: float, tip_B: np.ndarray, mode: Mode, target_x_mm: float = math.nan,
               target_y_mm: float = math.nan) -> bool:
        """Record the tip (3,) mm in B that refers to time ``t_s`` with the cable lengths at
        that time, and the target x, y (mm in B) in force (not finite: the tip's x, y). Only in
        LEARNING mode and while not full; returns True when recorded."""
        if mode is not Mode.LEARNING:
            self.skipped_mode += 1
            return False
        if self._n >= self.capacity:
            self.skipped_full += 1
            return False
        x, y, z = tip_B.item(0), tip_B.item(1), tip_B.item(2)
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            self.non_finite += 1
            return False
        pos = self._pos
        if not self.positions.at(t_s, pos):
            self.unaligned += 1
            return False
        n = self._n
        tips, lengths = self._tips, self._lengths
        tips[n, 0], tips[n, 1], tips[n, 2] = x, y, z
        finite = math.isfinite(target_x_mm) and math.isfinite(target_y_mm)
        self._targets[n, 0] = target_x_mm if finite else x
        self._targets[n, 1] = target_y_mm if finite else y
        s, zero = self.length_mm, self.zero_mm
        lengths[n, 0] = s - (pos.item(0) - zero.item(0))
        lengths[n, 1] = s - (pos.item(1) - zero.item(1))
        lengths[n, 2] = s - (pos.item(2) - zero.item(2))
        lengths[n, 3] = s - (pos.item(3) - zero.item(3))
        self._times[n] = t_s
        self._n = n + 1
        self.recorded += 1
        return True

    def snapshot(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the pairs held: tips (n, 3) mm in B, cable lengths (n, 4) mm."""
        n = self._n
        return self._tips[:n].copy(), self._lengths[:n].copy()

    def snapshot_into(self, tips: np.ndarray, lengths: np.ndarray) -> int:
        """Copy the pairs held into ``tips`` (>= n, 3) and ``lengths`` (>= n, 4); returns n."""
        n = self._n
        if tips.shape[0] < n or lengths.shape[0] < n:
            raise CachePoolError(f"snapshot_into needs room for {n} pairs, got "
                                 f"{tips.shape[0]} and {lengths.shape[0]}")
        np.copyto(tips[:n], self._tips[:n])
        np.copyto(lengths[:n], self._lengths[:n])
        return n

    def sent_xy(self) -> np.ndarray:
        """Copy of the targets (n, 2) x, y mm in B in force when the pairs were recorded."""
        return self._targets[:self._n].copy()

    def times(self) -> np.ndarray:
        """Copy of the times (s) the recorded pairs refer to."""
        return self._times[:self._n].copy()

    def clear(self) -> None:
        """Empty the pool (after the learner took its snapshot); encoder samples are kept."""
        self._n = 0
