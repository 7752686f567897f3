"""Per-call timing that tells work from waiting: wall and thread CPU time, calls after a gap.

On this VM a call's wall time also holds time the thread was not running (preempted by another
process, a vCPU stall); its thread CPU time (``time.thread_time_ns``) does not. And a call that
comes after a few ms of other activity (a 250 Hz loop's tick after its sleep) finds its caches
and branch predictors cold and costs several times what it costs called back to back.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable

import numpy as np

__all__ = ["after_gap_us", "no_gc", "per_call_wall_cpu_us"]


class no_gc:
    """Automatic garbage collection off inside the block (the loop keeps it out of its ticks)."""

    def __enter__(self) -> no_gc:
        self._was = gc.isenabled()
        gc.disable()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._was:
            gc.enable()


def _timed(fn: Callable[[], object], calls: int, gap_s: float) -> tuple[np.ndarray, np.ndarray]:
    wall = np.empty(calls)
    cpu = np.empty(calls)
    tw = time.perf_counter_ns
    tc = time.thread_time_ns
    for i in range(calls):
        if gap_s:
            time.sleep(gap_s)
        c0 = tc()
        w0 = tw()
        fn()
        w1 = tw()
        c1 = tc()
        wall[i] = w1 - w0
        cpu[i] = c1 - c0
    return wall * 1e-3, cpu * 1e-3


def per_call_wall_cpu_us(fn: Callable[[], object], calls: int) -> tuple[np.ndarray, np.ndarray]:
    """Wall and thread-CPU time of each of ``calls`` back-to-back calls, in us."""
    return _timed(fn, calls, 0.0)


def after_gap_us(fn: Callable[[], object], calls: int, gap_s: float = 0.004
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Wall and thread-CPU time (us) of ``calls`` calls, each after sleeping ``gap_s`` (s)."""
    if not gap_s > 0.0:
        raise ValueError(f"gap_s must be > 0 s, got {gap_s!r}")
    return _timed(fn, calls, gap_s)
