"""Loop timing: clocks, cyclic timer (deadlines, overruns, skip policy), histogram, real-time setup.

Timing is only asserted on the lockstep clock; the real clock is exercised for behaviour
(returns at or after the deadline, allocates nothing per tick), never for speed.
"""

from __future__ import annotations

import gc
import json
import math
import os
import shutil
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from controller.loop import realtime
from controller.loop.clock import LockstepClock, RealClock
from controller.loop.latency_histogram import LatencyHistogram
from controller.loop.timing import CyclicTimer, GcPause, realtime_setup

ROOT = Path(__file__).resolve().parents[1]
PERIOD = 0.004  # 250 Hz


# --- clocks -----------------------------------------------------------------------------------

def test_lockstep_clock_moves_only_when_told():
    c = LockstepClock(1.5)
    assert c.wait_until(100.0) == 1.5
    assert c.now_s() == 1.5
    assert c.advance(0.25) == 1.75
    assert c.advance_to(2.0) == 2.0
    with pytest.raises(ValueError, match="dt_s >= 0"):
        c.advance(-1e-3)
    with pytest.raises(ValueError, match="finite"):
        c.advance(math.nan)
    with pytest.raises(ValueError, match=">= now"):
        c.advance_to(1.0)


def test_real_clock_returns_at_or_after_deadline():
    c = RealClock(spin_s=100e-6)
    for dt in (0.0, 50e-6, 300e-6, 2e-3):
        deadline = c.now_s() + dt
        assert c.wait_until(deadline) >= deadline
    past = c.now_s() - 1.0
    assert c.wait_until(past) >= past
    with pytest.raises(ValueError, match="spin_s"):
        RealClock(spin_s=-1.0)


# --- cyclic timer -----------------------------------------------------------------------------

def test_lockstep_timer_ticks_at_exact_deadlines():
    clock = LockstepClock(10.0)
    timer = CyclicTimer(250.0, clock)
    timer.start(first_deadline_s=10.0)
    seen: list[tuple[int, float, float]] = []

    def tick(k: int, deadline: float) -> None:
        seen.append((k, deadline, clock.now_s()))
        clock.advance(PERIOD)  # one SYNC step per tick, as tdcr sim lockstep does

    assert timer.run(tick, n_ticks=50) == 50
    ks = [k for k, _, _ in seen]
    assert ks == list(range(50))
    for k, deadline, now in seen:
        assert deadline == pytest.approx(10.0 + k * PERIOD, abs=1e-12)
        assert now == pytest.approx(deadline, abs=1e-12)
    assert timer.overruns == 0 and timer.skipped == 0 and timer.ticks == 50
    assert timer.lateness.count == 50 and timer.lateness.max_us < 1e-3
    assert timer.compute.percentile(50) == pytest.approx(PERIOD * 1e6, rel=0.03)


def _slow_tick_run(policy: str) -> tuple[CyclicTimer, list[int], list[float]]:
    clock = LockstepClock(0.0)
    timer = CyclicTimer(250.0, clock, skip_policy=policy)
    timer.start(first_deadline_s=0.0)
    ks: list[int] = []
    starts: list[float] = []

    def tick(k: int, deadline: float) -> None:
        ks.append(k)
        starts.append(clock.now_s())
        clock.advance(2.5 * PERIOD if k == 3 else 0.2 * PERIOD)  # tick 3 is slow

    def idle(slack_s: float) -> None:  # what a real wait would spend until the next deadline
        if slack_s > 0.0:
            clock.advance(slack_s)

    timer.run(tick, n_ticks=8, gap=idle)
    return timer, ks, starts


def test_overrun_skip_policy_keeps_the_phase():
    timer, ks, starts = _slow_tick_run("skip")
    # tick 3 ends at 3P + 2.5P = 5.5P > deadline 4: ticks 4 and 5 are skipped, 6 runs on time
    assert ks == [0, 1, 2, 3, 6, 7, 8, 9]
    assert timer.overruns == 1
    assert timer.skipped == 2
    assert timer.ticks == 8
    assert timer.deadline_s == pytest.approx(10 * PERIOD)
    for k, t in zip(ks, starts, strict=True):
        assert t == pytest.approx(k * PERIOD, abs=1e-12)  # on the original grid
    assert timer.lateness.max_us < 1e-3


def test_overrun_catch_up_runs_missed_ticks_late():
    timer, ks, starts = _slow_tick_run("catch_up")
    assert ks == list(range(8))
    assert timer.skipped == 0
    # tick 4 starts at 5.5P, ends at 5.7P > 5P (overrun); tick 5 ends at 5.9P < 6P (on time)
    assert timer.overruns == 2
    assert starts[4] == pytest.approx(5.5 * PERIOD)
    assert starts[6] == pytest.approx(6 * PERIOD)
    assert timer.lateness.max_us == pytest.approx(1.5 * PERIOD * 1e6, rel=1e-6)
    # each overrun is kept with its time, its wake-up lateness and its work
    rec = timer.overrun_ticks()
    assert [r["t_s"] for r in rec] == pytest.approx([3 * PERIOD, 4 * PERIOD])
    assert rec[0]["lateness_us"] == pytest.approx(0.0, abs=1e-3)
    assert rec[0]["compute_us"] == pytest.approx(2.5 * PERIOD * 1e6, rel=1e-6)
    assert rec[1]["lateness_us"] == pytest.approx(1.5 * PERIOD * 1e6, rel=1e-6)
    assert timer.stats()["overrun_ticks"] == rec


def test_timer_rejects_bad_input_and_misuse():
    clock = LockstepClock()
    with pytest.raises(ValueError, match="rate_hz"):
        CyclicTimer(0.0, clock)
    with pytest.raises(ValueError, match="spin_s"):
        CyclicTimer(500.0, clock, spin_s=0.01)
    with pytest.raises(ValueError, match="skip_policy"):
        CyclicTimer(250.0, clock, skip_policy="drop")
    with pytest.raises(TypeError, match="clock"):
        CyclicTimer(250.0, object())  # type: ignore[arg-type]
    timer = CyclicTimer(250.0, clock)
    with pytest.raises(RuntimeError, match="done"):
        timer.done()
    timer.wait()
    with pytest.raises(RuntimeError, match="twice"):
        timer.wait()
    with pytest.raises(ValueError, match="stop"):
        timer.run(lambda k, t: None)


def test_real_clock_timer_runs_and_counts():
    timer = CyclicTimer(2000.0, RealClock())
    timer.start()
    first = timer.deadline_s
    n = timer.run(lambda k, t: None, n_ticks=40)
    assert n == 40 == timer.ticks
    assert timer.lateness.count == 40 and timer.lateness.min_us >= 0.0
    # every tick ran on the grid: counted ticks plus skipped ones span the elapsed deadlines
    assert timer.index == 40 + timer.skipped
    assert timer.deadline_s == pytest.approx(first + timer.index / 2000.0, abs=1e-9)


def test_prewarm_runs_once_before_each_tick_on_a_real_clock():
    events: list[tuple[str, int]] = []
    timer = CyclicTimer(1000.0, RealClock(), prewarm=lambda: events.append(("warm", -1)),
                        prewarm_s=300e-6)
    timer.run(lambda k, t: events.append(("tick", k)), n_ticks=20)
    kinds = [e[0] for e in events]
    assert kinds == ["warm", "tick"] * 20  # one pre-warm, then its tick, every cycle
    assert timer.lateness.count == 20 and timer.lateness.min_us >= 0.0


def test_prewarm_is_never_called_on_a_lockstep_clock_and_is_checked():
    calls = []
    clock = LockstepClock()
    timer = CyclicTimer(250.0, clock, prewarm=lambda: calls.append(1), prewarm_s=400e-6)
    timer.run(lambda k, t: clock.advance(PERIOD), n_ticks=5)
    assert calls == [] and timer.ticks == 5
    with pytest.raises(ValueError, match="prewarm_s"):
        CyclicTimer(250.0, clock, prewarm=lambda: None, prewarm_s=PERIOD)
    with pytest.raises(TypeError, match="prewarm"):
        CyclicTimer(250.0, clock, prewarm=42, prewarm_s=1e-4)  # type: ignore[arg-type]


def _traced_growth(run_ticks, warm: int, n: int) -> tuple[int, int]:
    files = {str(ROOT / "controller" / "loop" / f) for f in
             ("timing.py", "clock.py", "latency_histogram.py", "realtime.py")}
    filters = [tracemalloc.Filter(True, f) for f in files]
    run_ticks(warm)
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.take_snapshot().filter_traces(filters)
        base, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        run_ticks(n)
        _, peak = tracemalloc.get_traced_memory()
        after = tracemalloc.take_snapshot().filter_traces(filters)
    finally:
        tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, "filename"))
    return grown, peak - base


@pytest.mark.parametrize("which", ["lockstep", "real"])
def test_no_allocation_per_tick(which):
    if which == "lockstep":
        clock = LockstepClock()
        timer = CyclicTimer(250.0, clock)

        def tick(k: int, t: float) -> None:
            clock.advance(PERIOD)
        runs = (300, 20000)
    else:
        timer = CyclicTimer(5000.0, RealClock(spin_s=50e-6))

        def tick(k: int, t: float) -> None:
            pass
        runs = (300, 3000)
    grown, peak = _traced_growth(lambda n: timer.run(tick, n_ticks=n), *runs)
    # live counters are re-created int objects (a few hundred bytes in all); anything kept per
    # tick would be >= 16 B x thousands of ticks
    assert grown < 1024
    assert peak < 4096  # no per-tick buffers: transient small objects only


# --- histogram --------------------------------------------------------------------------------

def test_histogram_percentiles_match_numpy():
    rng = np.random.default_rng(5)
    data = np.concatenate([rng.lognormal(np.log(20.0), 0.8, 20000),
                           rng.uniform(0.0, 0.05, 500),  # below lo_us
                           [3e7]])  # above hi_us
    h = LatencyHistogram(lo_us=0.1, hi_us=1e7, bins_per_decade=100)
    for v in data:
        h.record_us(float(v))
    assert h.count == data.size
    assert h.max_us == data.max() and h.min_us == data.min()
    assert h.sum_us == pytest.approx(data.sum())
    width = 10 ** (1 / 100) - 1
    for p in (5, 25, 50, 75, 90, 99, 99.9):
        assert h.percentile(p) == pytest.approx(np.percentile(data, p), rel=width)
    assert h.percentile(100) == data.max()
    assert h.percentile(0) == data.min()


def test_histogram_known_data_and_layout():
    h = LatencyHistogram(lo_us=1.0, hi_us=1000.0, bins_per_decade=10)
    assert h.n_log_bins == 30 and h.counts().size == 32 and h.edges_us().size == 33
    for v in range(1, 1001):
        h.record_us(float(v))
    assert h.percentile(50) == pytest.approx(500.5, rel=10 ** 0.1 - 1)
    assert h.counts()[-1] == 1  # 1000 itself goes to the overflow bin
    h.record_us(-5.0)
    assert h.min_us == 0.0 and h.counts()[0] == 1
    with pytest.raises(ValueError, match=r"\[0, 100\]"):
        h.percentile(101)
    with pytest.raises(ValueError, match="empty"):
        LatencyHistogram().percentile(50)
    with pytest.raises(ValueError, match="hi_us"):
        LatencyHistogram(lo_us=10.0, hi_us=1.0)


def test_histogram_merge_and_from_counts():
    a, b = LatencyHistogram(), LatencyHistogram()
    for v in (1.0, 2.0, 3.0):
        a.record_us(v)
    for v in (100.0, 200.0):
        b.record_us(v)
    c = LatencyHistogram.from_counts(list(b.counts()), lo_us=b.lo_us, hi_us=b.hi_us,
                                     bins_per_decade=b.bins_per_decade, min_us=b.min_us,
                                     max_us=b.max_us, sum_us=b.sum_us)
    assert c.percentile(50) == b.percentile(50)
    a.merge(c)
    assert a.count == 5 and a.max_us == 200.0 and a.min_us == 1.0
    assert a.percentile(50) == pytest.approx(3.0, rel=0.03)
    with pytest.raises(ValueError, match="layout"):
        a.merge(LatencyHistogram(bins_per_decade=10))
    with pytest.raises(ValueError, match="bin counts"):
        LatencyHistogram.from_counts([1, 2], lo_us=1.0, hi_us=10.0, bins_per_decade=10,
                                     min_us=1.0, max_us=2.0, sum_us=3.0)


# --- real-time setup --------------------------------------------------------------------------

_CHILD = """
import json, logging, os, sys
sys.path.insert(0, {root!r})
logging.basicConfig(level=logging.WARNING, stream=sys.stderr, format="%(message)s")
from controller.loop.timing import realtime_setup
r = realtime_setup(cpu=0, priority=10)
r = r.as_dict()
r["policy_is_fifo"] = os.sched_getscheduler(0) == os.SCHED_FIFO
r["affinity"] = sorted(os.sched_getaffinity(0))
print(json.dumps(r))
"""


def _run_child(prefix: list[str]) -> tuple[dict, str]:
    proc = subprocess.run([*prefix, sys.executable, "-c", _CHILD.format(root=str(ROOT))],
                          capture_output=True, text=True, timeout=60, check=True)
    return json.loads(proc.stdout), proc.stderr


def test_realtime_setup_report_matches_the_kernel():
    """In a child process (the test process keeps its policy): the report tells the truth."""
    report, stderr = _run_child([])
    assert report["sched_fifo"] == report["policy_is_fifo"]
    assert report["cpus"] == report["affinity"] == [0]
    assert len(report["problems"]) == stderr.count("refused")


def test_realtime_setup_without_privileges_warns_and_reports():
    """Real kernel refusals: root with CAP_SYS_NICE and CAP_IPC_LOCK dropped, or a plain user."""
    if os.geteuid() == 0:
        setpriv = shutil.which("setpriv")
        if setpriv is None:
            pytest.skip("running as root and setpriv is missing: cannot drop the capabilities")
        prefix = [setpriv, "--inh-caps=-all", "--bounding-set=-sys_nice,-ipc_lock"]
    else:
        prefix = []
    report, stderr = _run_child(prefix)
    if report["policy_is_fifo"]:
        pytest.skip("this unprivileged user may use SCHED_FIFO (RLIMIT_RTPRIO)")
    assert report["sched_fifo"] is False and report["priority"] is None
    assert "SCHED_FIFO refused (EPERM): run with CAP_SYS_NICE or as root" in stderr
    assert "the loop runs without real-time priority" in stderr
    if not report["memory_locked"]:
        assert "mlockall refused" in stderr and "CAP_IPC_LOCK" in stderr
    assert any("SCHED_FIFO" in p for p in report["problems"])


def test_realtime_setup_failures_are_warnings(monkeypatch, caplog):
    def refuse(*args):
        raise PermissionError(1, "Operation not permitted")

    class NoLibc:
        def __init__(self, *a, **k):
            raise OSError("no libc")

    def einval(*args):
        raise OSError(22, "Invalid argument")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(realtime.ctypes, "CDLL", NoLibc)
    monkeypatch.setattr(os, "sched_setaffinity", einval)
    with caplog.at_level("WARNING", logger="controller.loop.realtime"):
        r = realtime_setup(cpu=0, priority=50)
    assert not r.sched_fifo and not r.memory_locked and r.cpus is None and not r.complete
    assert len(r.problems) == 3 and len(caplog.records) == 3
    assert "SCHED_FIFO refused (EPERM)" in r.problems[0]
    assert "mlockall unavailable" in r.problems[1]
    assert "CPU affinity refused (EINVAL)" in r.problems[2]
    caplog.clear()
    quiet = realtime_setup(priority=50, lock_memory=False, warn=False)
    assert quiet.problems and not caplog.records


def test_realtime_setup_rejects_bad_input():
    with pytest.raises(ValueError, match="priority"):
        realtime_setup(priority=0)
    with pytest.raises(ValueError, match="priority"):
        realtime_setup(priority=100)
    with pytest.raises(ValueError, match="not a CPU of this machine"):
        realtime_setup(cpu=os.cpu_count() or 1)
    with pytest.raises(ValueError, match="at least one CPU"):
        realtime_setup(cpu=[])


# --- garbage collector pause ------------------------------------------------------------------

class _Node:
    def __init__(self) -> None:
        self.me = self


def test_gc_pause_keeps_collector_out_and_collects_in_gap():
    was = gc.isenabled()
    with GcPause(threshold=10, generation=0, min_slack_s=1e-3) as gcp:
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0
        for _ in range(50):
            _Node()  # cycles: only the collector frees them
        assert gc.get_count()[0] >= 10
        assert gcp.gap(slack_s=1e-4) is False  # not enough slack: nothing collected
        assert gc.get_count()[0] >= 10
        assert gcp.gap(slack_s=2e-3) is True
        assert gcp.collections == 1 and gc.get_count()[0] < 10
        assert gcp.gap(slack_s=2e-3) is False  # not due any more
        with pytest.raises(RuntimeError, match="already active"):
            gcp.__enter__()
    assert gc.isenabled() == was
    assert gc.get_freeze_count() == 0
    with pytest.raises(ValueError, match="generation"):
        GcPause(generation=3)


def test_gc_pause_with_timer_gap():
    clock = LockstepClock()
    timer = CyclicTimer(250.0, clock)
    timer.start(0.0)

    def tick(k: int, t: float) -> None:
        _Node()
        clock.advance(PERIOD / 2)  # half a period of slack every tick

    with GcPause(threshold=20, generation=0, min_slack_s=1e-3) as gcp:
        timer.run(tick, n_ticks=100, gap=gcp.gap)
    assert gcp.collections >= 4


def test_cpu_wakeup_latency_request_is_written_held_and_refused_clearly(tmp_path, monkeypatch):
    """The PM QoS request: a 4-byte int written to the device and its file kept open (the
    kernel drops the request when it is closed); held once per process; a device that cannot
    be opened is named with the fix, and bad input is refused."""
    monkeypatch.setattr(realtime, "_cpu_latency_fd", None)
    missing = tmp_path / "no_such_device"
    msg = realtime.hold_cpu_wakeup_latency(0, device=str(missing))
    assert msg is not None and str(missing) in msg and "ENOENT" in msg
    assert realtime._cpu_latency_fd is None
    with pytest.raises(ValueError, match="max_us"):
        realtime.hold_cpu_wakeup_latency(-1, device=str(missing))
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    assert realtime.hold_cpu_wakeup_latency(0, device=str(dev)) is None
    fd = realtime._cpu_latency_fd
    try:
        assert fd is not None and os.fstat(fd).st_ino == dev.stat().st_ino  # still open
        assert int.from_bytes(dev.read_bytes(), sys.byteorder, signed=True) == 0
        assert len(dev.read_bytes()) == 4
        assert realtime.hold_cpu_wakeup_latency(0, device=str(missing)) is None  # already held
    finally:
        os.close(fd)
