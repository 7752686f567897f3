"""Safety filter rules, stop reasons and the ramp to the straight pose."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from controller.loop.safety import (
    MAX_HOLD_TICKS,
    STOP_ACTIONS,
    SafetyError,
    SafetyFilter,
    Stop,
    StopAction,
    StopReason,
    StraightRamp,
    Verdict,
)
from tests.tick_alloc import TICK_ALLOC_SLACK_BYTES, tick_alloc_bytes


@pytest.fixture()
def sf(rig):
    return SafetyFilter(rig)


def test_small_command_passes_unchanged(sf):
    cmd = np.array([0.01, -0.02, -0.01, 0.02])
    assert sf.apply(cmd) is Verdict.OK
    np.testing.assert_array_equal(sf.setpoint, cmd)
    assert sf.count(Verdict.OK) == 1


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_output_holds_last_safe_setpoint(sf, bad):
    sf.apply(np.array([0.05, 0.0, -0.05, 0.0]))
    safe = sf.setpoint.copy()
    assert sf.apply(np.array([0.0, bad, 0.0, 0.0])) is Verdict.HELD_NON_FINITE
    np.testing.assert_array_equal(sf.setpoint, safe)
    assert sf.count(Verdict.HELD_NON_FINITE) == 1
    assert sf.last_hold is Verdict.HELD_NON_FINITE


def test_output_beyond_travel_holds(rig, sf):
    cmd = np.array([rig.drives.position_max_mm + 1.0, 0.0, 0.0, 0.0])
    assert sf.apply(cmd) is Verdict.HELD_OUT_OF_RANGE
    np.testing.assert_array_equal(sf.setpoint, np.zeros(4))
    assert sf.count(Verdict.HELD_OUT_OF_RANGE) == 1


def test_clamped_to_tendon_limits(rig):
    hi, lo = rig.safety.tendon_max_mm, rig.safety.tendon_min_mm
    sf = SafetyFilter(rig, initial_mm=np.array([hi - 0.01, lo + 0.01, 0.0, 0.0]))
    cmd = np.array([hi + 2.0, lo - 2.0, 0.0, 0.0])  # inside the travel, beyond the limits
    assert rig.drives.position_max_mm > hi + 2.0
    assert sf.apply(cmd) is Verdict.CLAMPED
    np.testing.assert_allclose(sf.setpoint, [hi, lo, 0.0, 0.0])


def test_clamp_limits_follow_the_zero(rig):
    zero = np.array([1.0, -1.0, 0.5, 0.0])
    sf = SafetyFilter(rig, zero_mm=zero)
    np.testing.assert_allclose(sf.hi, np.minimum(zero + rig.safety.tendon_max_mm,
                                                 rig.drives.position_max_mm))
    np.testing.assert_allclose(sf.lo, zero + rig.safety.tendon_min_mm)


def test_rate_limited_keeps_direction(rig, sf):
    cmd = np.array([10.0, -5.0, -10.0, 5.0])
    step = rig.safety.tendon_rate_mm_s / rig.loop.rate_hz
    assert sf.apply(cmd) is Verdict.RATE_LIMITED
    np.testing.assert_allclose(sf.setpoint, cmd / 10.0 * step)
    ticks = 1
    while sf.apply(cmd) is Verdict.RATE_LIMITED:
        ticks += 1
        assert ticks < 10_000
    np.testing.assert_allclose(sf.setpoint, cmd)
    assert ticks == math.ceil(10.0 / step) - 1  # the last step fits and passes as OK


def test_workspace_check(rig, sf):
    r = rig.safety.workspace_radius_mm
    assert sf.check_desired(0.6 * r, 0.6 * r)
    assert not sf.check_desired(r * 0.8, r * 0.8)
    assert not sf.check_desired(math.nan, 0.0)
    assert not sf.check_desired(math.inf, 0.0)
    assert sf.hold(Verdict.HELD_DESIRED_OUTSIDE) is Verdict.HELD_DESIRED_OUTSIDE
    assert sf.count(Verdict.HELD_DESIRED_OUTSIDE) == 1
    with pytest.raises(SafetyError, match="not a hold verdict"):
        sf.hold(Verdict.OK)


def test_long_run_of_holds_requests_a_named_stop(sf):
    bad = np.array([math.nan, 0.0, 0.0, 0.0])
    for _ in range(MAX_HOLD_TICKS):
        sf.apply(bad)
    assert sf.stop_request is None
    sf.apply(bad)
    assert sf.stop_requested
    stop = sf.stop_request
    assert stop is not None and stop.reason is StopReason.NON_FINITE_OUTPUT
    assert stop.action is StopAction.RAMP
    assert "non-finite model output" in str(stop)
    sf.apply(np.zeros(4))
    assert sf.stop_request is None


def test_tracker_lost_holds_without_stop(sf):
    for _ in range(MAX_HOLD_TICKS * 2):
        sf.hold(Verdict.HELD_TRACKER_LOST)
    assert not sf.stop_requested and sf.stop_request is None
    assert STOP_ACTIONS[StopReason.TRACKER_LOST] is StopAction.HOLD


def test_stop_reasons_named():
    assert set(STOP_ACTIONS) == set(StopReason)
    fe = Stop.emcy(2, 0x8611)
    assert fe.reason is StopReason.FOLLOWING_ERROR and fe.action is StopAction.QUICK_STOP
    assert "node 2" in str(fe) and "0x8611" in str(fe)
    oc = Stop.emcy(3, 0x2310)
    assert oc.reason is StopReason.EMCY and "overcurrent" in oc.detail
    assert Stop.of(StopReason.SIGTERM).action is StopAction.RAMP
    assert Stop.of(StopReason.HEARTBEAT_LOST, node_id=4).action is StopAction.STOP
    assert str(Stop.of(StopReason.TPDO_LOST, node_id=1)).startswith("TPDO lost on node 1")


def test_a_drive_stop_is_named_by_the_safe_states_cause_not_its_text():
    """``drive_stop`` maps ``Epos4Drives.safe_cause``; the text beside it only describes (a
    reason that mentions a heartbeat but was a lost TPDO is a TPDO_LOST stop)."""
    from types import SimpleNamespace

    from controller.loop.control_loop import drive_stop
    from firmware_bridge.epos4 import SafeCause

    def drives(cause, text="node 1 lost: heartbeat consumer saw no TPDO", **kw):
        return SimpleNamespace(safe_reason=text, safe_cause=cause, fault=[None] * 4,
                               node_ids=[1, 2, 3, 4], bus_failed="", **kw)

    want = {SafeCause.TPDO_LOST: StopReason.TPDO_LOST,
            SafeCause.HEARTBEAT_LOST: StopReason.HEARTBEAT_LOST,
            SafeCause.REBOOTED: StopReason.DRIVE_REBOOTED,
            SafeCause.BUS: StopReason.BUS_ERROR,
            SafeCause.LEFT_OPERATIONAL: StopReason.DRIVE_FAULT,
            SafeCause.BAD_TARGET: StopReason.DRIVE_FAULT,
            SafeCause.FAULT: StopReason.DRIVE_FAULT}
    for cause, reason in want.items():
        stop = drive_stop(drives(cause))
        assert stop.reason is reason and stop.detail == drives(cause).safe_reason, cause
    assert set(want) | {SafeCause.NONE, SafeCause.EMCY} == set(SafeCause)


def test_ramp_reaches_straight_within_rate_limit(rig):
    rate = 250.0
    start = np.array([10.0, -10.0, 5.0, -5.0])
    ramp = StraightRamp(start, rig.safety, rate)
    assert ramp.duration_s == pytest.approx(rig.safety.stop_ramp_s)
    out = np.empty(4)
    prev = start.copy()
    max_step = 0.0
    for n in itertools.count(1):
        done = ramp.step(out)
        max_step = max(max_step, float(np.max(np.abs(out - prev))))
        prev = out.copy()
        if done:
            break
        assert n < 10_000
    assert n == round(rig.safety.stop_ramp_s * rate)
    np.testing.assert_allclose(out, np.zeros(4), atol=1e-12)
    assert max_step <= rig.safety.tendon_rate_mm_s / rate + 1e-12
    assert ramp.step(out) and np.all(out == 0.0)  # stays at the pose


def test_ramp_slows_down_for_the_rate_limit(rig):
    safety = dataclasses.replace(rig.safety, stop_ramp_s=0.2)
    zero = np.array([0.5, 0.5, 0.5, 0.5])
    ramp = StraightRamp(np.array([18.0, -18.0, 0.0, 0.0]), safety, 500.0, zero)
    assert ramp.duration_s == pytest.approx(18.5 / safety.tendon_rate_mm_s)
    out = np.empty(4)
    steps = [out.copy() for _ in range(ramp.ticks) if ramp.step(out) or True]
    np.testing.assert_allclose(steps[-1], zero)
    d = np.abs(np.diff(np.array(steps), axis=0)).max()
    assert d <= safety.tendon_rate_mm_s / 500.0 + 1e-12


def test_bad_arguments(rig):
    with pytest.raises(SafetyError, match="outside the modules' travel"):
        SafetyFilter(rig, initial_mm=np.array([100.0, 0.0, 0.0, 0.0]))
    with pytest.raises(SafetyError, match="4 finite module positions"):
        SafetyFilter(rig, zero_mm=np.zeros(3))
    with pytest.raises(SafetyError, match="rate_hz"):
        SafetyFilter(rig, rate_hz=0.0)


def test_tick_allocates_nothing(sf):
    cmds = itertools.cycle([np.array([0.5, -0.5, 0.2, 0.1]), np.array([30.0, 0, 0, 0]),
                            np.array([math.nan, 0, 0, 0]), np.array([-0.5, 0.5, 0.1, 0.2])])

    def tick() -> None:
        if sf.check_desired(10.0, 20.0):
            sf.apply(next(cmds))
        _ = sf.stop_requested

    growth, peak = tick_alloc_bytes(tick)
    assert sf.count(Verdict.RATE_LIMITED) > 0 and sf.count(Verdict.HELD_NON_FINITE) > 0
    assert growth <= 64 and peak <= TICK_ALLOC_SLACK_BYTES, (growth, peak)
