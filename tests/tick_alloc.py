"""Helper for the allocation-free-tick tests: traced memory of a repeated call."""

from __future__ import annotations

import sys
import tracemalloc
from collections.abc import Callable

# A numpy temporary costs >= ~130 bytes (object + data) and a 6x6 one ~800: a tick that makes
# none stays within this of an empty call (Python ints and floats are a few dozen bytes).
TICK_ALLOC_SLACK_BYTES = 100


WARMUP_CALLS = 3000  # counters bumped every few calls leave the small-int cache (<= 256)


def _measure(fn: Callable[[], object], n: int) -> tuple[int, int]:
    # tracemalloc traces every thread, and a test process may have others (the pytest-xdist
    # worker's message thread allocates whenever work arrives). A long GIL switch interval
    # keeps them from running while the calls, which do not block, are measured.
    switch = sys.getswitchinterval()
    sys.setswitchinterval(30.0)
    tracemalloc.start()
    try:
        # warm up while tracing, so objects a call replaces were themselves traced
        for _ in range(WARMUP_CALLS):
            fn()
        base, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        for _ in range(n):
            fn()
        cur, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
        sys.setswitchinterval(switch)
    return cur - base, peak - base


def tick_alloc_bytes(fn: Callable[[], object], n: int = 2000) -> tuple[int, int]:
    """(growth, peak) in bytes of ``n`` calls of ``fn`` beyond those of an empty call."""
    g0, p0 = _measure(lambda: None, n)
    g, p = _measure(fn, n)
    return g - g0, p - p0
