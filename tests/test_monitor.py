"""Quality monitor: RMVDPE per loop and the learning/application hysteresis."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from controller.learning.monitor import Mode, MonitorError, QualityMonitor, next_mode
from controller.trajectories import circle
from tests.tick_alloc import TICK_ALLOC_SLACK_BYTES, tick_alloc_bytes

N = 100


def feed_loop(mon: QualityMonitor, offset_mm: float, missing: int = 0):
    """One circle loop measured ``offset_mm`` outside the desired points (radially)."""
    pts = circle(120.0, N).points
    for k, (x, y) in enumerate(pts):
        r = math.hypot(x, y)
        m = np.array([x + offset_mm * x / r, y + offset_mm * y / r, 190.0])
        if k < missing:
            m[:] = math.nan
        done = mon.add_point(float(x), float(y), m)
        assert done == (k == N - 1)
    return mon.end_loop()


def test_next_mode_hysteresis():
    T, b = 1.0, 0.1
    L, A = Mode.LEARNING, Mode.APPLICATION
    assert next_mode(L, 1.0, T, b) is L
    assert next_mode(L, 0.95, T, b) is L  # below T but inside the band
    assert next_mode(L, 0.89, T, b) is A
    assert next_mode(A, 1.05, T, b) is A  # above T but inside the band
    assert next_mode(A, 1.11, T, b) is L
    assert next_mode(A, math.nan, T, b) is A
    assert next_mode(L, math.nan, T, b) is L
    # no band: learning while R >= T, application once R < T
    assert next_mode(L, 1.0, T, 0.0) is L
    assert next_mode(L, 0.999, T, 0.0) is A
    assert next_mode(A, 1.0, T, 0.0) is A
    assert next_mode(A, 1.001, T, 0.0) is L


def test_monitor_switches_with_band(rig):
    mon = QualityMonitor.from_rig(rig, N)
    s = rig.robot.length_mm
    assert mon.mode is Mode.LEARNING
    # RMVDPE = offset / s * 100: 2 %, 0.95 %, 0.85 %, 1.05 %, 1.15 %
    modes = [feed_loop(mon, pct * s / 100.0).mode_after for pct in (2.0, 0.95, 0.85, 1.05, 1.15)]
    assert modes == [Mode.LEARNING, Mode.LEARNING, Mode.APPLICATION, Mode.APPLICATION,
                     Mode.LEARNING]
    np.testing.assert_allclose(mon.rmvdpe_history(), [2.0, 0.95, 0.85, 1.05, 1.15], rtol=1e-9)
    assert [r.switched for r in mon.history] == [False, False, True, False, True]
    assert [r.index for r in mon.history] == list(range(5))


def test_rmvdpe_is_mean_xy_error_percent(rig):
    mon = QualityMonitor.from_rig(rig, N)
    pts = circle(120.0, N).points
    rng = np.random.default_rng(5)
    errs = []
    for x, y in pts:
        e = rng.normal(0.0, 1.5, 2)
        errs.append(math.hypot(*e))
        mon.add_point(float(x), float(y), np.array([x + e[0], y + e[1], 150.0]))
    rec = mon.end_loop()
    assert rec.rmvdpe_pct == pytest.approx(100.0 * np.mean(errs) / rig.robot.length_mm)
    assert rec.metrics.max_vdpe_mm == pytest.approx(max(errs))


def test_missing_points_left_out_and_empty_loop_keeps_mode(rig):
    mon = QualityMonitor.from_rig(rig, N)
    rec = feed_loop(mon, 1.0, missing=30)
    assert rec.metrics.n_missing == 30 and rec.metrics.n_points == 70
    assert rec.rmvdpe_pct == pytest.approx(0.5)
    assert mon.mode is Mode.APPLICATION
    rec = feed_loop(mon, 0.0, missing=N)  # tracker lost for the whole loop
    assert math.isnan(rec.rmvdpe_pct) and mon.mode is Mode.APPLICATION


def test_learning_disabled_stays_in_application(rig):
    mon = QualityMonitor.from_rig(rig, N, learning_enabled=False)
    assert mon.mode is Mode.APPLICATION
    assert feed_loop(mon, 10.0).mode_after is Mode.APPLICATION


def test_partial_last_loop(rig):
    mon = QualityMonitor.from_rig(rig, N)
    for x, y in circle(120.0, N).points[:40]:
        mon.add_point(float(x), float(y), np.array([x + 3.0, y, 150.0]))
    rec = mon.end_loop()
    assert rec.metrics.n_points == 40 and rec.metrics.mvdpe_mm == pytest.approx(3.0)


def test_bad_use(rig):
    mon = QualityMonitor.from_rig(rig, 2)
    with pytest.raises(MonitorError, match="no points"):
        mon.end_loop()
    mon.add_point(0.0, 0.0, np.zeros(3))
    mon.add_point(0.0, 0.0, np.zeros(3))
    with pytest.raises(MonitorError, match="end_loop"):
        mon.add_point(0.0, 0.0, np.zeros(3))
    mon.discard_loop()
    assert mon.points == 0 and mon.history == []
    with pytest.raises(MonitorError, match="points_per_loop"):
        QualityMonitor.from_rig(rig, 0)
    bad = dataclasses.replace(rig.learning, threshold_pct=0.5, band_pct=0.5)
    with pytest.raises(MonitorError, match="band_pct"):
        QualityMonitor(bad, 200.0, 100)


def test_add_point_allocates_nothing(rig):
    mon = QualityMonitor.from_rig(rig, 10_000)
    m = np.array([1.0, 2.0, 150.0])

    def tick() -> None:
        if mon.loop_complete:
            mon.discard_loop()  # end_loop is once per loop, not per tick
        mon.add_point(1.0, 2.0, m)
        mon.add_point(1.0, 2.0, m, 150.0, 3.0, 4.0)  # an excited point: its setpoint given

    growth, peak = tick_alloc_bytes(tick)
    assert growth <= 64 and peak <= TICK_ALLOC_SLACK_BYTES, (growth, peak)


def test_an_excited_loop_does_not_end_learning_and_reports_the_models_miss(rig):
    """A loop whose setpoints the excitation moved off the path keeps learning even when its
    tip is on the path; its model miss is the tip against the setpoints it was given."""
    mon = QualityMonitor.from_rig(rig, N)
    for x, y in circle(120.0, N).points:  # the tip on the path; the setpoint 12 mm outside it
        mon.add_point(float(x), float(y), np.array([x, y, 190.0]), setpoint_x=x + 12.0,
                      setpoint_y=float(y))
    rec = mon.end_loop(excited=True)
    assert rec.metrics.mvdpe_mm == pytest.approx(0.0, abs=1e-9)
    assert rec.excited and rec.mode_after is Mode.LEARNING
    assert rec.model_mvdpe_mm == pytest.approx(12.0) and rec.model_max_vdpe_mm == pytest.approx(
        12.0)
    plain = feed_loop(mon, 0.5)  # not excited: the same loop would switch
    assert plain.mode_after is Mode.APPLICATION and not plain.excited
    assert plain.model_mvdpe_mm == pytest.approx(plain.metrics.mvdpe_mm)
