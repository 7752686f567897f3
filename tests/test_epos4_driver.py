"""EPOS4 driver against the emulated drives: in-process (virtual bus) and unit tests."""

from __future__ import annotations

import itertools
import time

import can
import pytest
from _sim import SDO_TIMEOUT_BESIDE_REALTIME_S
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.loop.control_loop import drive_stop
from controller.loop.safety import StopReason
from firmware_bridge import pdo_frames as pf
from firmware_bridge.cia402 import State
from firmware_bridge.epos4 import Epos4Drives, Epos4Error, SafeCause, SdoConfigError
from simulator.epos4_emulator import Epos4EmulatorGroup, follower

_names = itertools.count()


def run_cycles(drv: Epos4Drives, n: int, targets=None, until=None) -> int:
    """Poll + tick n times at the rig's cycle; stop early when until() is true."""
    period = drv.cycle_ms / 1000.0
    for k in range(n):
        drv.poll()
        if until is not None and until():
            return k
        drv.tick(targets)
        time.sleep(period)
    drv.poll()
    return n


@pytest.fixture
def setup(rig):
    ch = f"drv{next(_names)}"
    emu_bus = can.Bus(interface="virtual", channel=ch)
    drv_bus = can.Bus(interface="virtual", channel=ch)
    group = Epos4EmulatorGroup(emu_bus, rig.drives.node_ids)
    group.on_sync = follower(group, 2000)  # ~0.11 mm per cycle
    group.start()
    drv = Epos4Drives(drv_bus, rig, sdo_timeout=SDO_TIMEOUT_BESIDE_REALTIME_S)
    yield group, drv
    group.stop()
    emu_bus.shutdown()
    drv_bus.shutdown()


def test_bring_up_configures_and_enables(setup, rig):
    group, drv = setup
    drv.bring_up()
    assert drv.all_enabled
    cpm = rig.drives.counts_per_mm
    for node in group.nodes:
        assert node.enabled and node.nmt_state == 0x05
        assert node.mode == 8
        assert node._stored(0x60C2, 1) == 4  # 250 Hz -> 4 ms
        assert node._stored(0x6065, 0) == round(rig.drives.following_error_window_mm * cpm)
        assert node._stored(0x607D, 1) == round(rig.drives.position_min_mm * cpm)
        assert node._stored(0x607D, 2) == round(rig.drives.position_max_mm * cpm)
        assert node._stored(0x1017, 0) == rig.drives.heartbeat_ms
        assert node._stored(0x1016, 1) >> 16 == drv.master_node_id


def test_cyclic_targets_reach_drives_and_positions_come_back_in_mm(setup, rig):
    group, drv = setup
    drv.bring_up()
    targets = [0.5, -0.3, 0.0, 1.25]
    run_cycles(drv, 40, targets)
    cpm = rig.drives.counts_per_mm
    assert [n.target_counts for n in group.nodes] == [round(t * cpm) for t in targets]
    assert drv.position_mm == pytest.approx(targets, abs=1e-4)
    assert not drv.safe_state and drv.tx_dropped == 0
    run_cycles(drv, 5, None)  # None keeps the last targets
    assert [n.target_counts for n in group.nodes] == [round(t * cpm) for t in targets]


def test_wait_for_tpdos_lockstep_style(setup, rig):
    group, drv = setup
    drv.bring_up()
    for k in range(30):  # as fast as the drives answer, no sleeping: lockstep
        drv.tick([0.01 * k, 0, 0, 0])
        assert drv.wait_for_tpdos(1.0)
    assert group.nodes[0].target_counts == round(0.29 * rig.drives.counts_per_mm)
    assert not drv.safe_state
    group.stop()
    drv.tick(None)
    assert not drv.wait_for_tpdos(0.05)


def test_wait_for_tpdos_also_waits_for_a_due_current(setup, rig):
    """TPDO2 (current) follows TPDO1: a due one is waited for, so lockstep readings do not
    depend on how fast the machine is."""
    _group, drv = setup
    drv.bring_up()
    seen = 0
    for _ in range(4 * pf.CURRENT_EVERY_N_SYNC):
        drv.tick([0.0] * 4)
        assert drv.wait_for_tpdos(1.0)
        assert max(drv.current_age) < pf.CURRENT_EVERY_N_SYNC, drv.current_age
        seen += drv.current_age.count(0)
    assert seen >= 3 * 4  # every drive's current came every CURRENT_EVERY_N_SYNC SYNCs
    # a due current that has not come: not fresh, and the late node is named
    drv.current_age[2] = pf.CURRENT_EVERY_N_SYNC
    assert not drv.tpdos_fresh() and drv.late_nodes() == [drv.node_ids[2]]
    drv.current_age[2] = pf.CURRENT_EVERY_N_SYNC + 1  # a lost one is not waited for forever
    assert drv.tpdos_fresh()


def test_lockstep_with_simulated_clock_has_no_false_losses(rig):
    """Lockstep: the emulator's timers run on simulated time (one cycle per SYNC), the loop
    ticks as fast as the drives answer; heartbeats then keep their period in cycles."""
    ch = f"lock{next(_names)}"
    emu_bus, drv_bus = (can.Bus(interface="virtual", channel=ch) for _ in range(2))
    cycle_s = 1.0 / rig.loop.rate_hz
    group = Epos4EmulatorGroup(emu_bus, rig.drives.node_ids,
                               clock=lambda: group.sync_count * cycle_s)
    group.on_sync = follower(group, 2000)
    group.start()
    try:
        drv = Epos4Drives(drv_bus, rig, sdo_timeout=SDO_TIMEOUT_BESIDE_REALTIME_S)
        drv.bring_up()
        for _ in range(3 * drv.heartbeat_limit):
            drv.tick([0.2, 0, 0, 0])
            assert drv.wait_for_tpdos(1.0)
        assert not drv.safe_state, drv.safe_reason
        assert max(drv.hb_age) <= drv._hb_every + 1  # heartbeats every 25 SYNCs
    finally:
        group.stop()
        emu_bus.shutdown()
        drv_bus.shutdown()


def test_current_comes_back_every_nth_sync(setup):
    group, drv = setup
    drv.bring_up()
    for k, node in enumerate(group.nodes):
        node.actual_current_ma = 100 * (k + 1) - 250
    run_cycles(drv, 25, [0, 0, 0, 0])
    assert list(drv.current_ma) == [-150, -50, 50, 150]
    assert drv.status(3).current_ma == 150


def test_following_error_is_named_safe_state_then_reset(setup):
    group, drv = setup
    drv.bring_up()
    run_cycles(drv, 3, [0, 0, 0, 0])
    run_cycles(drv, 5, [10.0, 0, 0, 0])  # a 10 mm jump: far beyond the 2 mm window
    assert drv.safe_state
    assert drv.fault[0] is not None and drv.fault[0].name == "following error"
    assert "following error" in drv.safe_reason and "node 1" in drv.safe_reason
    stop = drive_stop(drv)
    assert stop.reason is StopReason.FOLLOWING_ERROR and stop.node_id == 1
    run_cycles(drv, 5, [10.0, 0, 0, 0])
    assert group.nodes[0].state == State.FAULT
    assert all(not n.enabled for n in group.nodes)  # the others quick-stopped
    held = [n.target_counts for n in group.nodes]
    run_cycles(drv, 3, [10.0, 5.0, 5.0, 5.0])
    assert [n.target_counts for n in group.nodes] == held  # safe state ignores targets
    drv.enable()
    assert drv.all_enabled and drv.fault == [None] * 4
    assert drv.safe_cause is SafeCause.NONE and not drv.safe_reason
    assert any(e.is_reset for e in drv.emcy_log)


def test_bad_targets(setup):
    group, drv = setup
    drv.bring_up()
    with pytest.raises(ValueError, match="needs 4 targets"):
        drv.tick([0.0, 0.0])
    run_cycles(drv, 3, [0.1, 0, 0, 0])
    run_cycles(drv, 3, [float("nan"), 0, 0, 0])
    assert drv.safe_state and "tendon 1 target nan" in drv.safe_reason
    assert drv.safe_cause is SafeCause.BAD_TARGET
    assert drive_stop(drv).reason is StopReason.DRIVE_FAULT
    assert group.nodes[0].target_counts == round(0.1 * drv.units.counts_per_mm)


def test_heartbeat_loss_detected_within_configured_cycles(setup):
    group, drv = setup
    drv.bring_up()
    run_cycles(drv, 2, [0, 0, 0, 0])
    group.nodes[2].heartbeat_muted = True
    n = run_cycles(drv, drv.heartbeat_limit + 30, [0, 0, 0, 0], until=lambda: drv.lost[2])
    assert drv.lost[2].startswith("no heartbeat")
    assert n <= drv.heartbeat_limit + 1
    assert drv.safe_state and "node 3 lost" in drv.safe_reason
    assert drv.safe_cause is SafeCause.HEARTBEAT_LOST
    assert drive_stop(drv).reason is StopReason.HEARTBEAT_LOST
    assert drv.lost[0] == drv.lost[1] == drv.lost[3] == ""


def test_tpdo_loss_detected(setup):
    group, drv = setup
    drv.bring_up()
    group.stop()  # the drives go silent
    n = run_cycles(drv, 20, [0, 0, 0, 0], until=lambda: all(drv.lost))
    assert n <= drv.tpdo_limit + 1
    assert all(lost.startswith("no TPDO") for lost in drv.lost)


def test_sdo_abort_is_reported_with_object_and_code(setup):
    _, drv = setup
    with pytest.raises(SdoConfigError) as info:
        drv.read_object(2, 0x2345, 0)
    text = str(info.value)
    assert "node 2" in text and "0x2345:00" in text and "0x06020000" in text
    assert "does not exist" in text


def test_a_silent_drive_times_out_with_the_object_named(rig):
    """A drive that stops answering SDOs: the rig's short timeout, then the node and object."""
    ch = f"silent{next(_names)}"
    emu_bus, drv_bus = (can.Bus(interface="virtual", channel=ch) for _ in range(2))
    group = Epos4EmulatorGroup(emu_bus, rig.drives.node_ids)
    group.start()
    try:
        drv = Epos4Drives(drv_bus, rig, sdo_timeout=0.2)
        assert drv.read_object(2, 0x1000, 0) > 0  # device type: answered
        group.stop()
        t0 = time.monotonic()
        with pytest.raises(SdoConfigError, match=r"node 2: SDO read 0x6041:00 failed: "
                                                 r"no response \(timeout\)"):
            drv.read_object(2, 0x6041, 0)
        assert time.monotonic() - t0 >= 0.2
    finally:
        group.stop()
        emu_bus.shutdown()
        drv_bus.shutdown()


def test_missing_drive_is_named(rig):
    bus = can.Bus(interface="virtual", channel=f"empty{next(_names)}")
    try:
        with pytest.raises(Epos4Error, match=r"no boot-up message from node\(s\) \[1, 2, 3, 4\]"):
            Epos4Drives(bus, rig, bootup_timeout=0.3).bring_up()
    finally:
        bus.shutdown()


def test_non_whole_ms_cycle_is_refused(rig):
    bad = rig.replace(loop=rig.loop.__class__(rate_hz=300.0))
    with pytest.raises(Epos4Error, match="whole ms"):
        Epos4Drives(None, bad)


def test_shutdown_quick_stops_and_disables(setup):
    group, drv = setup
    drv.bring_up()
    run_cycles(drv, 3, [0, 0, 0, 0])
    drv.shutdown()
    assert all(n.state == State.SWITCH_ON_DISABLED for n in group.nodes)
    assert all(n._stored(0x1016, 1) == 0 for n in group.nodes)  # no heartbeat fault later
    assert all(n.nmt_state == 0x7F for n in group.nodes)


class FullQueueBus(can.BusABC):
    """A bus whose transmit queue is always full (SocketCAN's ENOBUFS)."""

    def __init__(self) -> None:
        super().__init__(channel="full")
        self.sends = 0

    def send(self, msg, timeout=None):
        self.sends += 1
        raise can.CanOperationError("Failed to transmit: [Errno 105] No buffer space available",
                                    error_code=105)

    def _recv_internal(self, timeout):
        return None, False


def test_enobufs_is_counted_never_spun_on(rig):
    bus = FullQueueBus()
    drv = Epos4Drives(bus, rig)
    drv._cyclic = True  # unit test: skip bring-up
    drv.tick([0, 0, 0, 0])  # 4 RPDO + SYNC + master heartbeat (cycle 0)
    drv.tick([0, 0, 0, 0])  # 4 RPDO + SYNC
    assert drv.tx_dropped == 11
    assert bus.sends == 11  # one attempt per frame: no retry loop


class DeadBus(FullQueueBus):
    """A bus whose connection is gone: send and receive fail."""

    def send(self, msg, timeout=None):
        raise BrokenPipeError(32, "Broken pipe")

    def _recv_internal(self, timeout):
        raise ConnectionResetError(104, "Connection reset by peer")


def test_dead_bus_latches_safe_state_with_clear_error(rig):
    drv = Epos4Drives(DeadBus(), rig)
    drv._cyclic = True
    drv._armed = True  # as after a successful enable
    drv.tick([0, 0, 0, 0])
    assert drv.tx_dropped == 6
    # in operation it latches the safe state and says why (the loop stops on it, as a
    # BUS_ERROR), without raising out of the tick; the dead bus is not read again
    assert drv.poll() == 0
    assert drv.safe_state and drv.bus_failed.startswith("CAN bus receive failed: "
                                                        "ConnectionResetError")
    assert all(lost == drv.bus_failed for lost in drv.lost)
    assert drv.poll() == 0
    drv.shutdown()  # nothing reaches the drives: it says so and returns, no timeouts
    assert not drv.cyclic


def test_dead_bus_during_bring_up_raises_with_clear_error(rig):
    drv = Epos4Drives(DeadBus(), rig)
    drv._cyclic = True  # configured, not yet enabled (not armed): bring-up cannot go on
    with pytest.raises(Epos4Error, match="CAN bus receive failed: ConnectionResetError"):
        drv.poll()


class ErrorBus(FullQueueBus):
    """A bus whose receive reports a CAN error (error passive, remote server error)."""

    def _recv_internal(self, timeout):
        raise can.CanOperationError("bus error")


def test_receive_errors_are_counted_without_spinning(rig):
    drv = Epos4Drives(ErrorBus(), rig)
    drv._cyclic = True
    assert drv.poll() == 0
    assert drv.poll() == 0
    assert drv.rx_errors == 2  # one per poll: the drain loop stops at the error


class ListBus(can.BusABC):
    """Feeds a fixed list of frames to recv (isolates the driver's frame parsing)."""

    def __init__(self, frames) -> None:
        super().__init__(channel="list")
        self.frames = list(frames)

    def send(self, msg, timeout=None):
        pass

    def _recv_internal(self, timeout):
        return (self.frames.pop(0) if self.frames else None), False


cob_ids = st.sampled_from([0x181, 0x182, 0x281, 0x081, 0x083, 0x701, 0x704, 0x581, 0x123])


@settings(max_examples=200, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(cob_ids, st.binary(max_size=8)), max_size=20))
def test_arbitrary_frames_never_crash_poll(rig, frames):
    msgs = [can.Message(arbitration_id=c, data=d, is_extended_id=False) for c, d in frames]
    drv = Epos4Drives(ListBus(msgs), rig)
    drv._cyclic = True
    assert drv.poll() == len(msgs)
    assert drv.rx_bad <= len(msgs)
    # a good TPDO after garbage is still taken
    drv.bus.frames.append(can.Message(arbitration_id=0x181, data=b"\x37\x04\x10\x00\x00\x00",
                                      is_extended_id=False))
    drv.poll()
    assert drv.position_counts[0] == 16 and drv.state[0] == State.OPERATION_ENABLED
