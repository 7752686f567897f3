"""RigIO's move rules and the pre-flight encoder check, isolated from the bus by a stand-in
for the driver (the real driver on the simulator is in test_calibration_sim.py)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from calibration.preflight import check_encoders, check_tracker
from calibration.rig_io import RigIO, RigIOError


class _Drives:
    """Stand-in for Epos4Drives: modules jump to their targets, except ``stuck`` ones."""

    node_ids = (1, 2, 3, 4)

    def __init__(self, stuck: tuple[int, ...] = ()) -> None:
        self.position_mm = np.zeros(4)
        self.current_ma = np.full(4, 20)
        self.tpdo_age = [0] * 4
        self.safe_state = False
        self.safe_reason = ""
        self.sent: list[np.ndarray] = []
        self.stuck = stuck

    def tick(self, targets_mm):
        t = np.array(targets_mm, dtype=float)
        self.sent.append(t)
        for i in range(4):
            if i not in self.stuck:
                self.position_mm[i] = t[i]

    def poll(self) -> int:
        return 0

    def wait_for_tpdos(self, timeout: float) -> bool:
        return all(a == 0 for a in self.tpdo_age)

    def late_nodes(self) -> list[int]:
        return [n for n, a in zip(self.node_ids, self.tpdo_age, strict=True) if a]


def _io(rig, drives) -> RigIO:
    return RigIO(drives, None, rig, lockstep=True, min_tick_wall_s=0.0)


def test_move_ramps_no_faster_than_the_speed(rig):
    drives = _Drives()
    io = _io(rig, drives)
    io.move_to([2.0, -1.0, 0.0, 0.5], speed_mm_s=5.0, settle_ticks=0)
    steps = np.diff(np.array([np.zeros(4), *drives.sent]), axis=0)
    assert np.max(np.abs(steps)) <= 5.0 / rig.loop.rate_hz + 1e-12
    assert np.allclose(drives.sent[-1], [2.0, -1.0, 0.0, 0.5])
    assert io.robot_time_s == pytest.approx(len(drives.sent) / rig.loop.rate_hz)


def test_targets_outside_the_limits_or_not_finite_are_refused(rig):
    io = _io(rig, _Drives())
    with pytest.raises(RigIOError, match=r"tendon 3 target 30.000 mm is outside .*position_max"):
        io.move_to([0.0, 0.0, 30.0, 0.0])
    with pytest.raises(RigIOError, match="finite"):
        io.tick([0.0, np.nan, 0.0, 0.0])
    with pytest.raises(RigIOError, match="4 module positions"):
        io.tick([0.0, 0.0])
    with pytest.raises(RigIOError, match="max_velocity_mm_s"):
        io.move_to([0.0] * 4, speed_mm_s=500.0)


def test_a_drive_fault_stops_the_routine_with_its_reason(rig):
    drives = _Drives()
    io = _io(rig, drives)
    drives.safe_state, drives.safe_reason = True, "node 2 EMCY 0x8611 following error"
    with pytest.raises(RigIOError, match="following error"):
        io.hold(0.01)


def test_computation_runs_while_the_drives_keep_getting_ticks(rig):
    drives = _Drives()
    io = _io(rig, drives)
    io.min_tick_wall_s = 0.001

    def slow() -> str:
        time.sleep(0.1)
        return "done"

    assert io.run_while_holding(slow) == "done"
    assert len(drives.sent) >= 3  # the hold went on while it slept

    def broken() -> None:
        raise ValueError("fit exploded")

    with pytest.raises(ValueError, match="fit exploded"):
        io.run_while_holding(broken)


def test_encoder_check_names_the_tendon_that_does_not_move(rig):
    io = _io(rig, _Drives(stuck=(2,)))
    check = check_encoders(io)
    assert not check.ok
    assert "tendon 3 (node 3)" in check.detail and "encoder cable" in check.hint
    assert check_encoders(_io(rig, _Drives())).ok


def test_tracker_check_without_a_tracker_names_the_port(rig):
    check = check_tracker(_io(rig, _Drives()))
    assert not check.ok and "tracker.port" in check.hint
