"""``tdcr sim`` in its own process: drives over the cross-process bus, tracker on a pty and
over TCP."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from controller.loop.tracker_link import TrackerLink
from controller.rig_config import load_rig
from firmware_bridge.ndi.client import NdiClient, connect_from_rig
from simulator.sim_process import SimProcess, rig_on_sim


@pytest.fixture(scope="module")
def rig():
    return load_rig()


def _run(drives, client, targets, ticks, ramp_ticks=1):
    """Tick the drives towards ``targets`` (a linear ramp over ``ramp_ticks``; lockstep: each
    tick is one cycle of simulated time); return the newest tracker frame."""
    frame = None
    start = drives.position_mm.copy()
    for k in range(ticks):
        a = min(1.0, (k + 1) / ramp_ticks)
        drives.tick(start + a * (targets - start))
        assert drives.wait_for_tpdos(2.0)
        if k % 5 == 0:
            client.request("BX")
            client.wait_reply()  # lockstep: the frame of this tick, whatever the machine's load
        s = client.poll()
        if s is not None:
            frame = s.reply.handles[0]
    return frame


def test_lockstep_sim_follows_targets_and_tracks_the_tip(rig):
    with SimProcess("--lockstep") as sp:
        with rig_on_sim(sp, rig) as (drives, client, _):
            assert drives.all_enabled
            zero = np.zeros(4)
            f0 = _run(drives, client, zero, 60)
            assert f0 is not None and not f0.missing
            # pull tendon 1, release tendon 3: the modules get there, the marker moves
            targets = np.array([3.0, 0.0, -3.0, 0.0])
            f1 = _run(drives, client, targets, 150, ramp_ticks=100)  # 0.6 s at 250 Hz
            assert np.allclose(drives.position_mm, targets, atol=2e-3)
            assert f1 is not None and not f1.missing
            moved = np.linalg.norm(np.asarray(f1.position_mm) - np.asarray(f0.position_mm))
            assert moved > 10.0
            # frames count at 60 Hz of simulated time: 150 cycles of 4 ms = 36 frames
            assert 25 <= f1.frame_number - f0.frame_number <= 40
            assert not drives.safe_state, drives.safe_reason
            drives.shutdown()
    assert "STOPPED" in sp.stderr_text


def test_faults_scheduled_at_a_simulated_time_land_there_whatever_the_wall_clock(rig):
    """``at T_S COMMAND``: checked when sent, run at the lockstep SYNC whose simulated time
    reaches T_S (however long the client takes between SYNCs), reported on stderr."""
    import re

    with SimProcess("--lockstep") as sp:
        for bad, why in (("at -1 hide 1", "T_S must be"), ("at 1 unplug", "cannot be scheduled"),
                         ("at 1 fault 9 2310", "9"), ("at 1 hide", "index"),
                         ("at nan hide 1", "T_S must be")):
            answer = sp.command(bad)
            assert answer.startswith(f"ERR {bad}") and why in answer, answer
        assert sp.command("at 0.4 hide 0.2") == "OK at 0.4 hide 0.2"
        assert sp.command("at 0.8 fault 3 2310") == "OK at 0.8 fault 3 2310"
        with rig_on_sim(sp, rig) as (drives, client, _):
            f = _run(drives, client, np.zeros(4), 95)  # to 0.38 s
            assert f is not None and not f.missing
            time.sleep(0.5)  # the wall clock moves on; the simulated one does not
            f = _run(drives, client, np.zeros(4), 10)  # to 0.42 s: hidden since 0.40
            assert f is not None and f.missing
            f = _run(drives, client, np.zeros(4), 60)  # to 0.66 s: in view again
            assert f is not None and not f.missing
            assert not drives.safe_state, drives.safe_reason
            _run(drives, client, np.zeros(4), 40)  # to 0.82 s: drive 3 faulted at 0.80
            assert drives.safe_state and "3" in drives.safe_reason, drives.safe_reason
    ran = re.findall(r"tdcr sim: at t=([0-9.]+): (OK .*)", sp.stderr_text)
    assert [text for _, text in ran] == ["OK hide 0.2", "OK fault 3 2310"], sp.stderr_text
    assert 0.4 - 1e-9 <= float(ran[0][0]) < 0.4 + 0.0041  # the first SYNC at or past 0.4 s
    assert 0.8 - 1e-9 <= float(ran[1][0]) < 0.8 + 0.0041


def test_a_rebooted_drive_then_a_lost_bus_are_named_and_end_disabled(rig):
    """``reboot 2``: the drive's boot-up message puts the driver in its safe state, named a
    reboot, the drive counted as disabled (a reset drive is) and not waited for. ``kill-bus``:
    the transport goes away mid-operation; the driver latches a BUS_ERROR without raising, and
    the drives' own heartbeat consumers fault them (the lockstep rig's clock runs on)."""
    import time

    from controller.loop.control_loop import drive_stop
    from controller.loop.safety import StopReason
    from firmware_bridge.cia402 import State
    from firmware_bridge.epos4 import SafeCause

    with SimProcess("--lockstep") as sp:
        with rig_on_sim(sp, rig) as (drives, client, _):
            _run(drives, client, np.zeros(4), 20)
            assert sp.command("reboot 2") == "OK reboot 2"
            drives.tick(None)
            drives.wait_for_tpdos(2.0)
            assert drives.safe_state and "boot-up" in drives.safe_reason
            assert drives.safe_cause is SafeCause.REBOOTED
            assert drive_stop(drives).reason is StopReason.DRIVE_REBOOTED
            assert drives.state[1] is State.SWITCH_ON_DISABLED
            assert drives.wait_for_tpdos(2.0)  # the rebooted drive sends none: not waited for
            assert "2:SWITCH_ON_DISABLED/0x7f" in sp.command("status")
            assert sp.command("kill-bus") == "OK kill-bus"
            deadline = time.monotonic() + 10.0
            while not drives.bus_failed and time.monotonic() < deadline:
                drives.poll()
                time.sleep(0.01)
            assert drives.bus_failed.startswith("CAN bus receive failed")
            assert drive_stop(drives).reason is StopReason.BUS_ERROR
            states = ""
            while time.monotonic() < deadline:
                states = sp.command("status")
                if states.count("FAULT") == 3:
                    break
                time.sleep(0.1)
            assert states.count("FAULT") == 3, states  # 1, 3, 4 by their heartbeat consumers
            drives.shutdown()  # says the bus is gone and returns
            assert not drives.cyclic


def test_a_jammed_module_stops_following_its_target(rig):
    """``jam NODE``: the simulated spindle keeps its position whatever the drive commands."""
    from simulator.epos4_emulator import Epos4EmulatorGroup
    from simulator.rig_sim import SimulatedRig
    from simulator.sim_process import SimBridge

    class NoBus:
        def send(self, msg, timeout=None):
            pass

    sim = SimulatedRig(rig)
    group = Epos4EmulatorGroup(NoBus(), rig.drives.node_ids, clock=lambda: sim.t_s)
    bridge = SimBridge(rig, sim, group, lockstep=True)
    for node in group.nodes:
        node.state = type(node.state).OPERATION_ENABLED
        node.target_counts = round(2.0 * rig.drives.counts_per_mm)
    bridge.jammed.add(2)
    bridge.take_targets()
    targets = sim.actuators.targets_mm
    assert np.allclose(targets[[0, 1, 3]], 2.0) and targets[2] == sim.actuators.positions_mm[2]


def test_the_tracker_is_served_over_tcp_too_and_a_pulled_cable_is_reopened(rig):
    """``tdcr sim`` serves its tracker on the pty and as a Vega on 127.0.0.1 (READY's tcp=).
    ``unplug`` closes the TCP client's connection (a pulled Ethernet cable): the loop's next
    call raises OSError, its tracker link re-opens the same address once ``replug`` is done."""
    with SimProcess("--lockstep") as sp:
        assert sp.tcp.startswith("tcp://127.0.0.1:")
        vega = dataclasses.replace(rig, tracker=dataclasses.replace(rig.tracker, port=sp.tcp))
        client, tools = connect_from_rig(vega)
        # (no SYNC, no simulated time: the marker's first frame is not measured yet)
        assert client.tcp and client.read_frame("BX").reply.handle(tools.tip) is not None
        with NdiClient(sp.pty) as serial:  # the same tracker's serial line, at the same time
            serial.connect(115200)
            assert "Freeze Tag:" in serial.version()
        link = TrackerLink(lambda: connect_from_rig(vega), retry_s=0.05)
        try:
            assert sp.command("unplug") == "OK unplug"
            deadline = time.monotonic() + 5.0
            with pytest.raises(OSError) as lost:
                while time.monotonic() < deadline:
                    client.poll()
                    client.request("BX")
                    time.sleep(0.004)
            link.lost(client, lost.value)
            time.sleep(0.2)  # the link's tries meanwhile are refused
            answer = sp.command("replug")
            assert answer.startswith("OK replug pty=") and answer.endswith(f" tcp={sp.tcp}")
            deadline = time.monotonic() + 10.0
            while (new := link.take()) is None:
                assert time.monotonic() < deadline, link.last_error
                time.sleep(0.02)
            client, tools = new
            assert link.losses == link.reconnects == 1
            assert client.read_frame("TX").reply.handle(tools.tip) is not None
            client.stop_tracking()
        finally:
            client.close()
            link.close()
