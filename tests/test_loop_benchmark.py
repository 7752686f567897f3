"""The loop benchmark's machinery: the compiled C reference, the chunked run, the hooks, the JSON.

Runs the real benchmark for fractions of a second without real-time measures (mlockall would
lock the whole test process); asserts structure and consistency, never speed.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks import loop as bench
from controller.loop.latency_histogram import LatencyHistogram

FIGURE_KEYS = {"lateness_us_p50", "lateness_us_p99", "lateness_us_max", "overruns"}


@pytest.fixture(scope="module")
def reference_exe(tmp_path_factory):
    cc = bench.find_compiler()
    if cc is None:
        pytest.skip("no system C compiler")
    return bench.compile_reference(tmp_path_factory.mktemp("cref"), cc)


def test_c_reference_bins_like_the_project_histogram(reference_exe):
    tally = bench.LoopTally()
    flags = bench.run_reference_chunk(reference_exe, 1000.0, 0.2, tally, bench.RtOptions(0))
    assert set(flags) == {"sched_fifo", "memory_locked", "pinned"} and not flags["sched_fifo"]
    h = tally.lateness
    assert tally.ticks == 200 == h.count
    counts, edges = h.counts(), h.edges_us()
    occupied = np.flatnonzero(counts)
    # the exact min and max fall into the lowest and highest occupied bins: same layout
    assert edges[occupied[0]] <= h.min_us < edges[occupied[0] + 1]
    assert edges[occupied[-1]] <= h.max_us < edges[occupied[-1] + 1]
    assert h.min_us <= h.percentile(50) <= h.max_us
    assert tally.overruns <= tally.ticks


def test_c_reference_rejects_bad_arguments(reference_exe):
    import subprocess

    proc = subprocess.run([str(reference_exe), "0", "1", "0.1", "1e7", "100", "800", "0", "-1"],
                          capture_output=True, text=True, timeout=10)
    assert proc.returncode == 2 and "bad arguments" in proc.stderr


def test_project_chunk_accumulates_and_runs_between_hook():
    tally = bench.LoopTally()
    seen: list[int] = []
    ticks: list[int] = []
    bench.run_project_chunk(lambda k, t: ticks.append(k), 1000.0, 0.1, tally, bench.RtOptions(0),
                            150e-6, between=seen.append)
    bench.run_project_chunk(lambda k, t: None, 1000.0, 0.05, tally, bench.RtOptions(0), 150e-6)
    assert tally.ticks == 150 == tally.lateness.count == tally.compute.count
    assert seen == ticks[bench.WARMUP_TICKS:]  # once per measured tick, before its work
    with pytest.raises(ZeroDivisionError):
        bench.run_project_chunk(lambda k, t: 1 / 0, 1000.0, 0.01, bench.LoopTally(),
                                bench.RtOptions(0), 150e-6)


def test_learner_hook_median_ms():
    calls = []
    ms = bench.measure_learner_update_ms(lambda: calls.append(1), repeats=5)
    assert len(calls) == 6 and 0.0 <= ms < 1e3


def test_main_writes_the_keys(tmp_path):
    swaps: list[int] = []
    out = tmp_path / "loop.json"
    rc = bench.main(["--seconds", "0.2", "--chunk", "0.1", "--no-rt", "--swap-seconds", "2.1",
                     "--json", str(out)], tick_factory=lambda: (lambda k, t: None),
                    swap=lambda: swaps.append(1), learner_update=lambda: None)
    assert rc == 0
    data = json.loads(out.read_text())
    assert set(data["rates"]) == {"250", "500"}
    for rate in ("250", "500"):
        assert set(data["rates"][rate]) == {"project", "c_reference"}
        for loop in ("project", "c_reference"):
            figs = data["rates"][rate][loop]
            assert set(figs) == FIGURE_KEYS
            if loop == "project" or data["compiler"]:
                assert figs["lateness_us_p50"] <= figs["lateness_us_p99"] <= \
                    figs["lateness_us_max"]
                n = data["details"][rate][loop]["ticks"]
                assert n == round(0.2 * float(rate))
    assert data["rounds"] == 2
    assert data["tick_compute_us_median"] <= data["tick_compute_us_p99"]
    assert isinstance(data["swap_overruns"], int)
    assert len(swaps) == 3  # ticks 0, 250 and 500 of 525 at 250 Hz: one swap per second
    assert data["learner_update_ms_median"] is not None
    assert data["realtime"]["project"] is None  # --no-rt asked for nothing


def test_main_without_hooks_or_compiler_writes_null_with_note(tmp_path, monkeypatch):
    monkeypatch.setattr(bench, "find_compiler", lambda: None)
    out = tmp_path / "loop.json"
    bench.main(["--seconds", "0.05", "--chunk", "0.05", "--no-rt", "--json", str(out)],
               tick_factory=lambda: (lambda k, t: None))
    data = json.loads(out.read_text())
    assert data["swap_overruns"] is None and data["learner_update_ms_median"] is None
    assert {"swap_overruns", "learner_update_ms_median", "c_reference"} <= set(data["notes"])
    for rate in ("250", "500"):
        assert data["rates"][rate]["c_reference"] == dict.fromkeys(FIGURE_KEYS)
        assert data["rates"][rate]["project"]["overruns"] is not None


def test_loop_tally_figures_empty_and_filled():
    t = bench.LoopTally()
    assert t.figures() == {"lateness_us_p50": None, "lateness_us_p99": None,
                           "lateness_us_max": None, "overruns": None}
    t.lateness = LatencyHistogram()
    for v in (1.0, 2.0, 50.0):
        t.lateness.record_us(v)
    assert t.figures()["lateness_us_max"] == 50.0
