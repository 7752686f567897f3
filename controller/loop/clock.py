"""Clocks for the control loop: real monotonic time, or lockstep time that moves only when told.

Both clocks count seconds (float) on their own time base; only differences and deadlines on the
same clock mean anything. ``wait_until`` returns the clock's time after the wait.

* :class:`RealClock`: ``time.monotonic_ns``. Waiting sleeps (``time.sleep`` sleeps to an
  absolute monotonic deadline on Linux) to ``spin_s`` before the deadline, then spins, because a
  sleep alone wakes tens of microseconds late.
* :class:`LockstepClock`: time advances only through :meth:`LockstepClock.advance` (in
  ``tdcr sim`` lockstep, by one cycle per SYNC); waiting returns at once, so a run is
  deterministic and as fast as the computation allows.
"""

from __future__ import annotations

import math
import time
from typing import Protocol, runtime_checkable

__all__ = ["DEFAULT_SPIN_S", "Clock", "LockstepClock", "RealClock"]

DEFAULT_SPIN_S = 150e-6  # sleep to this long before a deadline, spin the rest


@runtime_checkable
class Clock(Protocol):
    """What the loop timer needs from a clock (seconds)."""

    def now_s(self) -> float:
        """The current time in s."""
        ...

    def wait_until(self, deadline_s: float, spin_s: float | None = None) -> float:
        """Return at or after ``deadline_s`` (s); returns the time then."""
        ...


def _check_spin(spin_s: float) -> float:
    spin = float(spin_s)
    if not math.isfinite(spin) or spin < 0.0 or spin > 1.0:
        raise ValueError(f"spin_s must be a finite number of seconds in [0, 1], got {spin_s!r}")
    return spin


class RealClock:
    """Monotonic wall time in s; ``wait_until`` sleeps, then spins the last ``spin_s``."""

    def __init__(self, spin_s: float = DEFAULT_SPIN_S) -> None:
        self.spin_s = _check_spin(spin_s)

    def now_s(self) -> float:
        """``time.monotonic_ns()`` in s."""
        return time.monotonic_ns() * 1e-9

    def wait_until(self, deadline_s: float, spin_s: float | None = None) -> float:
        """Sleep until ``spin_s`` before ``deadline_s`` (s), spin to it; return the time then.

        Returns at once when the deadline has passed. ``spin_s`` None means the clock's own.
        """
        spin = self.spin_s if spin_s is None else spin_s
        now = time.monotonic_ns() * 1e-9
        sleep_s = deadline_s - spin - now
        if sleep_s > 0.0:
            time.sleep(sleep_s)
            now = time.monotonic_ns() * 1e-9
        while now < deadline_s:
            now = time.monotonic_ns() * 1e-9
        return now


class LockstepClock:
    """Time that advances only when told (s); waiting never blocks.

    ``advance`` may be called from another thread (a float store is atomic under the GIL).
    """

    def __init__(self, t0_s: float = 0.0) -> None:
        t0 = float(t0_s)
        if not math.isfinite(t0):
            raise ValueError(f"t0_s must be finite, got {t0_s!r}")
        self._t = t0

    def now_s(self) -> float:
        """The lockstep time in s."""
        return self._t

    def advance(self, dt_s: float) -> float:
        """Move time forward by ``dt_s`` >= 0 (s); returns the new time."""
        dt = float(dt_s)
        if not math.isfinite(dt) or dt < 0.0:
            raise ValueError(f"advance needs a finite dt_s >= 0, got {dt_s!r}")
        self._t += dt
        return self._t

    def advance_to(self, t_s: float) -> float:
        """Move time forward to ``t_s`` (s, not before now); returns the new time."""
        t = float(t_s)
        if not math.isfinite(t) or t < self._t:
            raise ValueError(f"advance_to needs a finite time >= now ({self._t!r} s), got {t_s!r}")
        self._t = t
        return t

    def wait_until(self, deadline_s: float, spin_s: float | None = None) -> float:
        """Return the current time at once; lockstep time never moves by waiting."""
        return self._t
