"""The master heartbeat does not depend on the caller ticking (firmware_bridge.epos4).

Against a real-time ``tdcr sim`` (its emulated drives run the heartbeat consumer 0x1016 on the
monotonic clock, as real EPOS4s do), over the cross-process bus: the main thread stops ticking
and keeps the GIL busy for well over the consumer's timeout, and the drives must not fault; the
same pause without the producer thread faults them (so the test sees the thread's work); after
``shutdown()`` the thread is gone and the consumers are off.
"""

from __future__ import annotations

import time

import pytest

from controller.rig_config import load_rig
from firmware_bridge.cia402 import State
from firmware_bridge.epos4 import Epos4Drives
from firmware_bridge.transport import open_bus_from_url
from simulator.sim_process import SimProcess

EMCY_HEARTBEAT = 0x8130
PAUSE_S = 1.0  # the consumer's timeout is 0.3 s (drives.master_heartbeat_timeout_ms)

pytestmark = [pytest.mark.realtime, pytest.mark.slow]


def _busy(seconds: float) -> None:
    """Keep this thread computing in Python (holding the GIL between switches), no tick."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        sum(range(2000))


def _heartbeat_faults(drives: Epos4Drives) -> list[int]:
    return [m.node_id for m in drives.emcy_log if m.code == EMCY_HEARTBEAT]


def _tick_for(drives: Epos4Drives, seconds: float) -> None:
    period = drives.cycle_ms / 1000.0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        drives.poll()
        drives.tick(None)
        time.sleep(period)
    drives.poll()


def test_drives_keep_the_master_heartbeat_while_the_caller_does_not_tick():
    rig = load_rig()
    assert rig.drives.master_heartbeat_timeout_ms / 1000.0 < PAUSE_S / 2
    with SimProcess() as sp:  # real time: no --lockstep
        bus = open_bus_from_url(sp.bus, rig.bus.bitrate)
        try:
            drives = Epos4Drives(bus, rig)
            assert not drives.heartbeat_thread_alive
            drives.bring_up()
            assert drives.heartbeat_thread_alive and drives.all_enabled
            sent = drives.heartbeats_from_thread
            _busy(PAUSE_S)
            _tick_for(drives, 0.3)  # EMCYs sent during the pause are read now
            assert _heartbeat_faults(drives) == [], list(drives.emcy_log)
            assert not drives.safe_state, drives.safe_reason
            assert drives.all_enabled
            # ~one heartbeat per heartbeat_backup_s of the pause came from the thread
            assert drives.heartbeats_from_thread - sent >= PAUSE_S / drives.heartbeat_backup_s - 2
            # while the caller ticks, the tick's own heartbeats keep the thread mostly silent:
            # alone it sends one per heartbeat_backup_s (10 in 1.5 s); a stall of this loaded
            # machine in the ticking lets some through (4 of 10 seen in a loaded suite run)
            sent = drives.heartbeats_from_thread
            _tick_for(drives, 1.5)
            assert drives.heartbeats_from_thread - sent <= 0.6 * 1.5 / drives.heartbeat_backup_s
            drives.shutdown()
            assert not drives.heartbeat_thread_alive
            assert all(s == State.SWITCH_ON_DISABLED for s in drives.state)
            # the consumers were switched off before the heartbeat stopped: no fault now
            time.sleep(2 * rig.drives.master_heartbeat_timeout_ms / 1000.0)
            drives.poll()
            assert _heartbeat_faults(drives) == [], list(drives.emcy_log)

            # control: the same pause without the producer thread faults every drive
            again = Epos4Drives(bus, rig)
            again.bring_up()
            again.stop_heartbeat()
            assert not again.heartbeat_thread_alive
            _busy(PAUSE_S)
            deadline = time.monotonic() + 2.0
            while set(_heartbeat_faults(again)) != set(again.node_ids) and \
                    time.monotonic() < deadline:
                again.poll()
                time.sleep(0.01)
            assert set(_heartbeat_faults(again)) == set(again.node_ids)
            again.shutdown()
        finally:
            bus.shutdown()
