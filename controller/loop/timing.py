"""Timing of the control loop: absolute deadlines, overruns with a skip policy, lateness histogram.

Tick k is due at ``first + k * period`` (s, on the timer's clock), so the phase never drifts. A
tick's lateness is how long after its deadline the wait returned; an overrun is a tick that
ends after the next tick's deadline. Then ``skip_policy``:

* ``"skip"``: drop the ticks whose deadlines have passed and resume at the next deadline on the
  grid (the phase is kept; the dropped ticks are counted in ``skipped``).
* ``"catch_up"``: run the missed ticks back to back until the loop is on time again.

Per tick the timer does float arithmetic and two histogram stores; it allocates nothing that
outlives the tick.

Pre-warm (``prewarm`` with ``prewarm_s``): on a real clock the wait wakes ``prewarm_s`` before
the deadline instead of ``spin_s``, calls ``prewarm()`` and spins the rest. The loop passes its
model's forward on the last input: on this kind of VM a tick's code is evicted from the caches
while the thread sleeps, and the first call of the scripted model after a sleep costs five times
a call made right after another (measured ~200 against ~37 us), so the call inside the tick is
a warm one. The pre-warm's time is not in the tick's ``compute`` (it is before the deadline); a
pre-warm that runs past the deadline shows as lateness. Lockstep clocks never pre-warm.

The loop's tick content is a callable given to :meth:`CyclicTimer.run` (or the caller brackets
its own work with :meth:`CyclicTimer.wait` and :meth:`CyclicTimer.done`).

Re-exports :func:`realtime_setup`, :class:`RealtimeReport`, :class:`GcPause` and
:class:`LatencyHistogram`, the other parts of the loop's timing.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from controller.loop.clock import DEFAULT_SPIN_S, Clock, LockstepClock, RealClock
from controller.loop.latency_histogram import LatencyHistogram
from controller.loop.realtime import GcPause, RealtimeReport, realtime_setup

__all__ = [
    "SKIP_POLICIES",
    "Clock",
    "CyclicTimer",
    "GcPause",
    "LatencyHistogram",
    "LockstepClock",
    "RealClock",
    "RealtimeReport",
    "realtime_setup",
]

SKIP_POLICIES = ("skip", "catch_up")
# a tick ending within this of the next deadline is on time: lockstep time that is advanced by
# one period per tick accumulates rounding against the multiplied grid (1 ns < any real clock)
_TOLERANCE_S = 1e-9
#: overruns whose time, lateness and compute are kept (preallocated; later ones are counted only)
OVERRUN_RECORDS = 64


class CyclicTimer:
    """Runs a tick at ``rate_hz`` against absolute deadlines on ``clock``.

    ``lateness`` and ``compute`` are histograms (us) of wake-up lateness and of the time from
    wake-up to :meth:`done` (the work inside one tick); pass your own to accumulate over
    several timers. Counters: ``ticks``, ``overruns``, ``skipped``. The first
    :data:`OVERRUN_RECORDS` overruns are kept (:meth:`overrun_ticks`): when, and whether the
    wake-up or the work was late, which says where to look.
    """

    def __init__(self, rate_hz: float, clock: Clock, spin_s: float = DEFAULT_SPIN_S,
                 skip_policy: str = "skip", lateness: LatencyHistogram | None = None,
                 compute: LatencyHistogram | None = None,
                 prewarm: Callable[[], object] | None = None, prewarm_s: float = 0.0) -> None:
        rate = float(rate_hz)
        if not math.isfinite(rate) or rate <= 0.0:
            raise ValueError(f"rate_hz must be a finite positive rate in Hz, got {rate_hz!r}")
        self.period_s = 1.0 / rate
        spin = float(spin_s)
        if not math.isfinite(spin) or not 0.0 <= spin < self.period_s:
            raise ValueError(f"spin_s must be in [0, period={self.period_s:g} s), got {spin_s!r}")
        if skip_policy not in SKIP_POLICIES:
            raise ValueError(f"skip_policy must be one of {SKIP_POLICIES}, got {skip_policy!r}")
        if not isinstance(clock, Clock):
            raise TypeError(f"clock needs now_s() and wait_until(); got {type(clock).__name__}")
        pre = float(prewarm_s)
        if not math.isfinite(pre) or not 0.0 <= pre < self.period_s:
            raise ValueError(f"prewarm_s must be in [0, period={self.period_s:g} s), "
                             f"got {prewarm_s!r}")
        if prewarm is not None and not callable(prewarm):
            raise TypeError(f"prewarm must be callable, got {type(prewarm).__name__}")
        # pre-warming only where waiting is real (a lockstep wait returns at once)
        self._prewarm = prewarm if pre > 0.0 and not isinstance(clock, LockstepClock) else None
        self.prewarm_s = pre
        self.rate_hz = rate
        self.clock = clock
        self.spin_s = spin
        self.skip_policy = skip_policy
        self._skip = skip_policy == "skip"
        self.lateness = lateness if lateness is not None else LatencyHistogram()
        self.compute = compute if compute is not None else LatencyHistogram()
        self.ticks = 0
        self.overruns = 0
        self.skipped = 0
        # per overrun: deadline (s from the first), lateness (us), compute (us)
        self._overrun_rec = np.full((OVERRUN_RECORDS, 3), np.nan)
        self._first = math.nan
        self._index = 0
        self._deadline = math.nan
        self._woke = math.nan
        self._in_tick = False

    @property
    def started(self) -> bool:
        """True once :meth:`start` has fixed the deadline grid."""
        return not math.isnan(self._first)

    @property
    def in_tick(self) -> bool:
        """True between :meth:`wait` and :meth:`done` (a tick is open)."""
        return self._in_tick

    @property
    def index(self) -> int:
        """Grid index of the current (or next) tick; skipped ticks advance it too."""
        return self._index

    @property
    def deadline_s(self) -> float:
        """Deadline of the current (or next) tick in s on the clock."""
        return self._deadline

    def start(self, first_deadline_s: float | None = None) -> None:
        """Fix the grid: tick 0 is due at ``first_deadline_s`` (default now + one period)."""
        first = self.clock.now_s() + self.period_s if first_deadline_s is None \
            else float(first_deadline_s)
        if not math.isfinite(first):
            raise ValueError(f"first_deadline_s must be finite, got {first_deadline_s!r}")
        self._first = first
        self._index = 0
        self._deadline = first
        self._in_tick = False

    def wait(self) -> float:
        """Wait for the current tick's deadline, record its lateness; returns the deadline (s)."""
        if not self.started:
            self.start()
        if self._in_tick:
            raise RuntimeError("wait() called twice without done(): end the tick first")
        deadline = self._deadline
        if self._prewarm is not None:
            # sleep to prewarm_s before the deadline, warm the caches, spin the rest
            self.clock.wait_until(deadline - self.prewarm_s, 0.0)
            self._prewarm()
            now = self.clock.wait_until(deadline, self.prewarm_s)
        else:
            now = self.clock.wait_until(deadline, self.spin_s)
        self.lateness.record_us((now - deadline) * 1e6)
        self._woke = now
        self._in_tick = True
        return deadline

    def done(self) -> float:
        """End the tick: count an overrun, pick the next deadline; returns the slack in s.

        The slack is the time left until the next deadline (negative only under catch_up).
        """
        if not self._in_tick:
            raise RuntimeError("done() without wait(): start the tick with wait()")
        self._in_tick = False
        now = self.clock.now_s()
        compute_us = (now - self._woke) * 1e6
        self.compute.record_us(compute_us)
        self.ticks += 1
        period = self.period_s
        nxt = self._index + 1
        next_deadline = self._first + nxt * period
        if now > next_deadline + _TOLERANCE_S:
            if self.overruns < OVERRUN_RECORDS:
                rec = self._overrun_rec[self.overruns]
                rec[0] = self._deadline - self._first
                rec[1] = (self._woke - self._deadline) * 1e6
                rec[2] = compute_us
            self.overruns += 1
            if self._skip:
                k = int((now - self._first) / period) + 1
                while self._first + k * period <= now:
                    k += 1
                self.skipped += k - nxt
                nxt = k
                next_deadline = self._first + k * period
        self._index = nxt
        self._deadline = next_deadline
        return next_deadline - now

    def run(self, tick: Callable[[int, float], object], n_ticks: int | None = None,
            stop: Callable[[], bool] | None = None,
            gap: Callable[[float], object] | None = None) -> int:
        """Call ``tick(index, deadline_s)`` on each deadline; returns the number of ticks run.

        Stops after ``n_ticks`` (None: no limit) or when ``stop()`` is true before a tick.
        ``gap(slack_s)`` runs after each tick, outside the measured work (e.g.
        :meth:`GcPause.gap`).
        """
        if n_ticks is not None and (isinstance(n_ticks, bool) or not isinstance(n_ticks, int)
                                    or n_ticks < 0):
            raise ValueError(f"n_ticks must be an int >= 0 or None, got {n_ticks!r}")
        if n_ticks is None and stop is None:
            raise ValueError("run() needs n_ticks or a stop() callable, or it never returns")
        count = 0
        while n_ticks is None or count < n_ticks:
            if stop is not None and stop():
                break
            deadline = self.wait()
            try:
                tick(self._index, deadline)
            finally:
                slack = self.done()
            count += 1
            if gap is not None:
                gap(slack)
        return count

    def overrun_ticks(self) -> list[dict[str, float]]:
        """The first :data:`OVERRUN_RECORDS` overruns: ``t_s`` (the tick's deadline, s after
        the first tick's), ``lateness_us`` (its wake-up) and ``compute_us`` (its work)."""
        n = min(self.overruns, OVERRUN_RECORDS)
        return [{"t_s": round(float(t), 6), "lateness_us": round(float(late), 1),
                 "compute_us": round(float(work), 1)}
                for t, late, work in self._overrun_rec[:n]]

    def stats(self) -> dict[str, Any]:
        """Counters and lateness / compute summaries (us), JSON-ready."""
        return {"rate_hz": self.rate_hz, "ticks": self.ticks, "overruns": self.overruns,
                "skipped": self.skipped, "lateness": self.lateness.summary(),
                "compute": self.compute.summary(), "overrun_ticks": self.overrun_ticks()}
