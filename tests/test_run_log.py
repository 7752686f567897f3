"""Run log: round trip, crash safety (os._exit in a subprocess), drops when the writer lags."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from controller.learning.monitor import Mode
from controller.records.run_log import COLUMNS, RunLog, RunLogError, TickRecord, read_run_log
from tests.conftest import ROOT
from tests.tick_alloc import TICK_ALLOC_SLACK_BYTES, tick_alloc_bytes


def make_rows(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rows = np.round(rng.normal(0.0, 50.0, (n, len(COLUMNS))), 3)
    rows[:, 0] = np.arange(n) * 0.004
    rows[:, 9:12] = np.nan  # the real rig has no true tip
    rows[:, 20] = np.where(np.arange(n) < n // 2, Mode.LEARNING, Mode.APPLICATION)
    rows[:, 21] = np.arange(n) // 100
    rows[:, 22] = np.round(np.abs(rows[:, 22]), 1)  # lateness is written to 0.1 us
    rows[:, 27] = rows[:, 0] - np.minimum(np.arange(n), 50) * 0.004  # a 0.2 s hold
    return rows


def test_rows_round_trip(tmp_path):
    path = tmp_path / "run.csv"
    rows = make_rows(700)
    rec = TickRecord()
    with RunLog(path, write_interval_s=0.05, fsync_interval_s=0.1) as log:
        for r in rows:
            rec.set_scalars(r[0], int(r[20]), int(r[21]), r[22], r[27])
            np.copyto(rec.desired, r[1:3])
            np.copyto(rec.measured, r[3:6])
            np.copyto(rec.filtered, r[6:9])
            np.copyto(rec.true, r[9:12])
            np.copyto(rec.commanded, r[12:16])
            np.copyto(rec.actual, r[16:20])
            np.copyto(rec.correction, r[23:27])
            assert log.put(rec)
    assert log.dropped == 0 and log.written == 700 and log.fsyncs >= 1
    data = read_run_log(path)
    assert path.read_text().splitlines()[0] == ",".join(COLUMNS)
    for c, name in enumerate(COLUMNS):
        if name == "mode":
            expect = np.where(rows[:, 20] == Mode.LEARNING, "learning", "application")
            assert list(data[name]) == list(expect)
        else:
            np.testing.assert_allclose(data[name], rows[:, c], atol=1e-6, err_msg=name)
    assert np.all(np.isnan(data["true_x_mm"]))


def test_crash_leaves_file_readable_up_to_last_flush(tmp_path):
    path = tmp_path / "crash.csv"
    script = textwrap.dedent(f"""
        import os, sys, time
        import numpy as np
        sys.path.insert(0, {str(ROOT)!r})
        from controller.records.run_log import RunLog
        log = RunLog({str(path)!r}, write_interval_s=0.05, fsync_interval_s=0.1)
        row = np.zeros({len(COLUMNS)})
        for k in range(200):
            row[0] = k
            log.put(row)
        deadline = time.monotonic() + 20
        while log.written < 200 and time.monotonic() < deadline:
            time.sleep(0.01)
        print(log.written, flush=True)
        for k in range(200, 400):  # never drained: lost in the crash
            row[0] = k
            log.put(row)
        os._exit(3)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 3, proc.stderr
    assert proc.stdout.split() == ["200"]
    data = read_run_log(path)
    n = len(data["t_s"])
    assert 200 <= n <= 400
    np.testing.assert_array_equal(data["t_s"], np.arange(n))  # a clean prefix, whole rows


def test_drops_counted_when_the_writer_lags(tmp_path):
    path = tmp_path / "slow.csv"
    log = RunLog(path, capacity=8, write_interval_s=1.0, fsync_interval_s=1.0)
    rows = make_rows(100)
    accepted = [log.put(r) for r in rows]  # far faster than one write interval
    log.close()
    n_ok = sum(accepted)
    assert log.dropped == 100 - n_ok
    assert log.dropped >= 100 - 8 * 2  # the writer woke at most once meanwhile
    data = read_run_log(path)
    assert len(data["t_s"]) == n_ok == log.written
    np.testing.assert_allclose(data["t_s"], rows[np.array(accepted), 0], atol=1e-6)


def test_partial_last_line_is_left_out(tmp_path):
    path = tmp_path / "partial.csv"
    with RunLog(path) as log:
        log.put(make_rows(3)[0])
    with open(path, "a") as fh:
        fh.write("1.0,2.0,3")  # a write cut short
    assert len(read_run_log(path)["t_s"]) == 1


def test_bad_use(tmp_path):
    path = tmp_path / "x.csv"
    log = RunLog(path)
    with pytest.raises(RunLogError, match="already exists"):
        RunLog(path)
    log.close()
    with pytest.raises(RunLogError, match="closed"):
        log.put(np.zeros(len(COLUMNS)))
    with pytest.raises(RunLogError, match="capacity"):
        RunLog(tmp_path / "y.csv", capacity=0)
    with pytest.raises(RunLogError, match="fsync_interval_s"):
        RunLog(tmp_path / "z.csv", write_interval_s=0.5, fsync_interval_s=2.0)
    (tmp_path / "w.csv").write_text("a,b\n1,2\n")
    with pytest.raises(RunLogError, match="not a run log"):
        read_run_log(tmp_path / "w.csv")


def test_put_allocates_nothing(tmp_path):
    # the writer sleeps through the measurement (its own allocations would be traced too)
    log = RunLog(tmp_path / "a.csv", capacity=8192, write_interval_s=1.0, fsync_interval_s=1.0)
    rec = TickRecord()
    rec.set_scalars(1.0, Mode.LEARNING, 3, 12.5)
    try:
        growth, peak = tick_alloc_bytes(lambda: log.put(rec), n=2000)
    finally:
        log.close()
    assert log.dropped == 0 and log.written == 5000  # 3000 warm-up + 2000 measured puts
    assert growth <= 64 and peak <= TICK_ALLOC_SLACK_BYTES, (growth, peak)


def test_log_without_the_trajectory_clock_reads_it_as_tick_time(tmp_path):
    """A run log written before the traj_t_s column: the trajectory clock is the tick time."""
    path = tmp_path / "old.csv"
    rows = make_rows(5)[:, :27]
    fmt = ",".join(["%.6f"] + ["%.4f"] * 19 + ["%s", "%.0f", "%.1f"] + ["%.4f"] * 4)
    lines = [",".join(COLUMNS[:27])] + [fmt % (*r[:20], "learning", *r[21:27]) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    data = read_run_log(path)
    np.testing.assert_allclose(data["traj_t_s"], rows[:, 0], atol=1e-6)
