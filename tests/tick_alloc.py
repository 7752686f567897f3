"""Helper for the allocation-free-tick tests: traced memory of a repeated call."""

from __future__ import annotations

import gc
import sys
import tracemalloc
from collections.abc import Callable

# A numpy temporary costs >= ~130 bytes (object + data) and a 6x6 one ~800: a tick that makes
# none stays within this of an empty call (Python ints and floats are a few dozen bytes).
TICK_ALLOC_SLACK_BYTES = 100


WARMUP_CALLS = 3000  # counters bumped every few calls leave the small-int cache (<= 256)
#: the measured calls are traced in this many parts: tracemalloc traces every thread, and a
#: test process may have others (the pytest-xdist worker's message thread allocates whenever
#: work arrives). A call that allocates does so in every part; another thread's occasional
#: allocation lands in one part. The least of the parts is the call's.
PARTS = 3


def _measure(fn: Callable[[], object], n: int) -> tuple[int, int]:
    """(growth, peak) in bytes over ``n`` calls of ``fn``, after ``WARMUP_CALLS`` calls."""
    sizes = [n // PARTS + (1 if i < n % PARTS else 0) for i in range(PARTS)]
    growths, peaks = [], []
    # and the other threads wait meanwhile: a long GIL switch interval keeps them from taking
    # the GIL from calls that do not block
    switch = sys.getswitchinterval()
    sys.setswitchinterval(30.0)
    # nor does the garbage collector run in them: a process that ran other tests first holds
    # their garbage, and its finalisers allocated into a part (a 504-byte peak in each part)
    gc.collect()
    gc_was_on = gc.isenabled()
    gc.disable()
    tracemalloc.start()
    try:
        # warm up while tracing, so objects a call replaces were themselves traced
        for _ in range(WARMUP_CALLS):
            fn()
        for size in sizes:
            base, _ = tracemalloc.get_traced_memory()
            tracemalloc.reset_peak()
            for _ in range(size):
                fn()
            cur, peak = tracemalloc.get_traced_memory()
            growths.append(cur - base)  # a per-call leak of b bytes: b x size in every part
            peaks.append(peak - base)
    finally:
        tracemalloc.stop()
        if gc_was_on:
            gc.enable()
        sys.setswitchinterval(switch)
    return min(growths), min(peaks)


def tick_alloc_bytes(fn: Callable[[], object], n: int = 2000) -> tuple[int, int]:
    """(growth, peak) in bytes of ``n`` calls of ``fn`` beyond those of an empty call."""
    g0, p0 = _measure(lambda: None, n)
    g, p = _measure(fn, n)
    return g - g0, p - p0
