"""The loop benchmark's in-process tick workload, its per-tick meter and the CPU-time helpers.

Structure and consistency only, never speed."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import torch

from benchmarks import loop as bench
from benchmarks.cpu_timing import after_gap_us, no_gc, per_call_wall_cpu_us
from benchmarks.loop_workload import PARTS, LoopWorkload


@pytest.fixture(scope="module")
def workload(rig):
    w = LoopWorkload(rate_hz=250.0, time_parts=True, rig=rig)
    yield w
    w.close()


def test_workload_runs_the_loop_parts_and_logs_each_tick(workload):
    before = workload.run_log._head
    start = workload.filter.accepted
    assert workload.frames == 0
    with torch.no_grad():
        for k in range(60):
            workload(k, 0.0)
    assert workload.run_log._head - before == 60  # one run-log row per tick
    assert workload.frames == 15  # 60 Hz frames over 0.24 s of 250 Hz ticks, from t = 0
    assert workload.filter.accepted - start >= 13  # all but the first (it starts the filter)
    assert np.isfinite(workload.safety.setpoint).all()
    # the setpoint moved from the straight pose towards the model's command (rate-limited)
    assert not np.allclose(workload.safety.setpoint, workload.zero)
    parts = workload.parts_summary()
    assert set(parts) == set(PARTS)
    assert all(0.0 <= f["us_median"] <= f["us_p99"] for f in parts.values())


def test_workload_log_reaches_its_file(rig):
    w = LoopWorkload(rate_hz=250.0, rig=rig)
    path = w.run_log.path
    with torch.no_grad():
        for k in range(10):
            w(k, 0.0)
    assert w.parts_summary() is None
    w.run_log.close()
    lines = path.read_text().splitlines()
    w._tmp.cleanup()
    assert len(lines) == 11  # header + 10 rows
    assert not path.exists()


def test_tick_meter_counts_cpu_and_switches():
    meter = bench.TickMeter()
    calls = []

    def busy(k: int, t: float) -> None:
        calls.append(k)
        t_end = time.thread_time_ns() + 200_000  # 200 us of this thread's CPU
        while time.thread_time_ns() < t_end:
            pass

    def sleeper(k: int, t: float) -> None:
        time.sleep(0.002)  # a voluntary switch: counted, kept out of the unswitched figure

    work = meter.wrap(busy)
    for k in range(20):
        work(k, 0.0)
    assert calls == list(range(20)) and meter.ticks == 20
    assert meter.cpu.percentile(50) >= 200.0
    sleepy = meter.wrap(sleeper)
    for k in range(5):
        sleepy(k, 0.0)
    figs = meter.figures()
    assert figs["tick_metered_ticks"] == 25
    assert figs["tick_switched_ticks"] >= 5
    assert meter.wall_unswitched.count == 25 - figs["tick_switched_ticks"]
    assert figs["tick_cpu_us_median"] <= figs["tick_cpu_us_p99"]


def test_loop_thread_runs_without_autograd():
    seen = []
    bench.run_project_chunk(lambda k, t: seen.append(torch.is_grad_enabled()), 1000.0, 0.02,
                            bench.LoopTally(), bench.RtOptions(0), 150e-6, warmup=2)
    assert seen and not any(seen)
    assert torch.is_grad_enabled()  # the caller's thread is untouched


def test_main_reports_cpu_and_parts(tmp_path, rig):
    out = tmp_path / "loop.json"
    rc = bench.main(["--seconds", "0.1", "--chunk", "0.1", "--no-rt", "--workload", "loop",
                     "--parts", "--json", str(out)])
    assert rc == 0
    data = json.loads(out.read_text())
    assert data["workload"] == "loop"
    assert data["tick_metered_ticks"] == round(0.1 * 250) + round(0.1 * 500)
    assert data["tick_cpu_us_median"] <= data["tick_cpu_us_p99"]
    assert set(data["tick_parts_us"]) == set(PARTS)
    with pytest.raises(SystemExit):
        bench.main(["--parts", "--workload", "mlp"])


def test_cpu_timing_helpers():
    w, c = per_call_wall_cpu_us(lambda: sum(range(2000)), 50)
    assert w.shape == c.shape == (50,) and (w > 0).all() and (c >= 0).all()
    w2, _ = after_gap_us(lambda: None, 3, gap_s=0.001)
    assert w2.shape == (3,)
    with pytest.raises(ValueError, match="gap_s"):
        after_gap_us(lambda: None, 1, gap_s=0.0)
    import gc

    with no_gc():
        assert not gc.isenabled()
    assert gc.isenabled()
