"""Tendon actuator model: step response, limits, stall, quantisation, no allocation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.rig_config import ActuationParams, DrivesConfig
from simulator.actuation import ActuationError, TendonActuators
from tests.tick_alloc import tick_alloc_bytes

ZERO_F = np.zeros(4)


def _fast(bandwidth_hz: float = 30.0) -> TendonActuators:
    """An actuator whose velocity limit stays out of the way of small steps."""
    return TendonActuators(DrivesConfig(max_velocity_mm_s=500.0),
                           ActuationParams(bandwidth_hz=bandwidth_hz, max_velocity_mm_s=1000.0))


@pytest.mark.parametrize("bandwidth_hz", [10.0, 30.0])
def test_step_response_time_constant(bandwidth_hz: float) -> None:
    act = _fast(bandwidth_hz)
    tau = 1.0 / (2 * math.pi * bandwidth_hz)
    dt = 1e-4
    act.set_targets_mm(np.array([0.5, -0.5, 0.2, 0.0]))
    t, t63 = 0.0, None
    while t < 10 * tau:
        act.step(dt, ZERO_F)
        t += dt
        if t63 is None and act.positions_mm[0] >= 0.5 * (1 - math.exp(-1)):
            t63 = t
    assert t63 == pytest.approx(tau, abs=2 * dt)
    np.testing.assert_allclose(act.positions_mm, [0.5, -0.5, 0.2, 0.0], atol=1e-4)


def test_step_response_exact_at_1khz() -> None:
    act = _fast(30.0)
    tau = 1.0 / (2 * math.pi * 30.0)
    act.set_targets_mm(np.full(4, 0.4))
    for _ in range(5):
        act.step(1e-3, ZERO_F)
    expect = 0.4 * (1 - math.exp(-5e-3 / tau))
    np.testing.assert_allclose(act.positions_mm, expect, atol=2 / act.counts_per_mm)


def test_velocity_limit() -> None:
    rig_drives = DrivesConfig()  # 20 mm/s, below the motor's 40 mm/s
    act = TendonActuators(rig_drives, ActuationParams())
    assert act.max_velocity_mm_s == 20.0
    act.set_targets_mm(np.array([5.0, -5.0, 1.0, 0.0]))
    vmax = 0.0
    for _ in range(100):  # 0.1 s
        act.step(1e-3, ZERO_F)
        vmax = max(vmax, float(np.max(np.abs(act.velocities_mm_s))))
    assert vmax == pytest.approx(20.0, rel=1e-9)
    np.testing.assert_allclose(act.positions_mm[:2], [2.0, -2.0], rtol=1e-9)
    for _ in range(400):
        act.step(1e-3, ZERO_F)
    np.testing.assert_allclose(act.positions_mm, [5.0, -5.0, 1.0, 0.0], atol=1e-4)


def test_stall_at_force_limit_and_release() -> None:
    act = TendonActuators(DrivesConfig(), ActuationParams(max_force_n=60.0, force_per_amp_n=40.0,
                                                          no_load_current_a=0.02))
    act.set_targets_mm(np.full(4, 1.0))
    force = np.array([60.0, 80.0, 59.0, 0.0])
    for _ in range(200):
        act.step(1e-3, force)
    assert act.positions_mm[0] == 0.0 and act.positions_mm[1] == 0.0  # stalled
    assert act.stalled.tolist() == [True, True, False, False]
    assert act.positions_mm[2] == pytest.approx(1.0, abs=1e-4)  # just below: pulls
    i_max = 0.02 + 60.0 / 40.0
    np.testing.assert_allclose(act.currents_a, [i_max, i_max, 0.02 + 59.0 / 40.0, 0.02])
    np.testing.assert_allclose(act.following_error_mm[:2], 1.0)
    # releasing against the same tension is always possible
    act.set_targets_mm(np.full(4, -1.0))
    act.step(1e-3, force)
    assert not act.stalled.any()
    assert np.all(act.velocities_mm_s[:2] < 0)
    for _ in range(300):
        act.step(1e-3, force)
    np.testing.assert_allclose(act.positions_mm, -1.0, atol=1e-4)


def test_current_follows_tension() -> None:
    act = TendonActuators(DrivesConfig(), ActuationParams())
    act.step(1e-3, np.array([0.0, 10.0, 20.0, -5.0]))
    p = ActuationParams()
    expect = p.no_load_current_a + np.array([0.0, 10.0, 20.0, 0.0]) / p.force_per_amp_n
    np.testing.assert_allclose(act.currents_a, expect)


def test_encoder_quantisation_and_count_targets() -> None:
    drives = DrivesConfig()
    act = TendonActuators(drives, ActuationParams())
    cpm = drives.counts_per_mm
    assert act.counts_per_mm == pytest.approx(4096 * 4.4 / 1.0)
    p = np.array([1.23456789, -0.00002, 3.3e-5, -7.5])
    act.reset(p)
    c = act.encoder_counts()
    assert c.dtype == np.int64
    np.testing.assert_array_equal(c, np.round(p * cpm).astype(np.int64))
    np.testing.assert_array_equal(c[1:3], [0, 1])  # below / above half a count
    np.testing.assert_array_equal(act.positions_mm, p)  # the truth stays continuous
    target = np.array([1000, -2000, 12345, 0], dtype=np.int64)
    act.set_targets_counts(target)
    for _ in range(500):
        act.step(1e-3, ZERO_F)
    assert np.max(np.abs(act.encoder_counts() - target)) <= 1
    with pytest.raises(ActuationError, match="integer"):
        act.set_targets_counts(np.array([1.5, 0, 0, 0]))


def test_following_error_window() -> None:
    act = TendonActuators(DrivesConfig(following_error_window_mm=2.0), ActuationParams())
    act.set_targets_mm(np.array([3.0, 1.0, -2.5, 0.0]))
    np.testing.assert_allclose(act.following_error_mm, [3.0, 1.0, -2.5, 0.0])
    assert act.following_error_exceeded.tolist() == [True, False, True, False]
    for _ in range(1000):
        act.step(1e-3, ZERO_F)
    assert not act.following_error_exceeded.any()
    np.testing.assert_allclose(act.following_error_mm, 0.0, atol=1e-4)


def test_step_allocates_nothing() -> None:
    act = TendonActuators(DrivesConfig(), ActuationParams())
    force = np.array([5.0, 70.0, 1.0, 2.0])
    act.set_targets_mm(np.array([3.0, 2.0, -1.0, 0.5]))
    growth, peak = tick_alloc_bytes(lambda: act.step(1e-3, force), n=1000)
    assert growth < 1024  # a leak of even one small object a step would show as > 10 kB
    assert peak < 512  # four (4,) temporaries alive at once would exceed this


def test_views_read_only_and_bad_input() -> None:
    act = TendonActuators(DrivesConfig(), ActuationParams())
    with pytest.raises(ValueError):
        act.positions_mm[0] = 1.0
    with pytest.raises(ValueError):
        act.encoder_counts()[0] = 1
    with pytest.raises(ActuationError, match="dt_s"):
        act.step(0.0, ZERO_F)
    with pytest.raises(ActuationError, match="tendon_force_n"):
        act.step(1e-3, np.zeros(3))
    with pytest.raises(ActuationError, match="float64"):
        act.step(1e-3, np.zeros(4, dtype=np.float32))
    with pytest.raises(ActuationError, match="targets_mm must have shape"):
        act.set_targets_mm(np.zeros(5))
    with pytest.raises(ActuationError, match="positions_mm must be finite"):
        act.reset(np.array([0.0, np.nan, 0.0, 0.0]))
