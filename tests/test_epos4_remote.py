"""Driver and emulated drives in separate processes over the cross-process bus (and vcan).

The test starts the bus server (remote) and ``python -m simulator.epos4_emulator`` itself,
on 127.0.0.1, and stops both. The same tests run on vcan0 where the kernel has it.
"""

from __future__ import annotations

import dataclasses
import struct
import subprocess
import sys
import threading
import time

import can
import canopen
import pytest
from _sim import SDO_TIMEOUT_BESIDE_REALTIME_S

from firmware_bridge import transport as tr
from firmware_bridge.cia402 import State
from firmware_bridge.epos4 import Epos4Drives, SdoConfigError
from firmware_bridge.epos4_od import EDS_PATH

VCAN_REASON = "no SocketCAN vcan0 on this machine (kernel CONFIG_CAN off or vcan0 not set up)"


def _start_emulator(url: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, "-m", "simulator.epos4_emulator", "--bus", url],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=str(tr._ROOT), env=tr.child_env())
    line: list[str] = []
    reader = threading.Thread(target=lambda: line.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(20.0)
    if not line or not line[0].startswith("READY"):
        proc.kill()
        _, err = proc.communicate(timeout=5)
        raise RuntimeError(f"emulator did not start: {line!r} {err[-2000:]}")
    return proc


def _stop(proc: subprocess.Popen[str]) -> None:
    proc.terminate()
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)
    for f in (proc.stdout, proc.stderr):
        if f is not None:
            f.close()


@pytest.fixture(scope="module", params=["remote", pytest.param("vcan", marks=[
    pytest.mark.vcan, pytest.mark.skipif(not tr.vcan_available(), reason=VCAN_REASON)])])
def bus_url(request):
    if request.param == "remote":
        server, url = tr.start_remote_server()
    else:
        server, url = None, "socketcan://vcan0"
    emu = _start_emulator(url)
    yield url
    _stop(emu)
    if server is not None:
        server.stop()


@pytest.fixture
def drv(bus_url, rig):
    # Three processes share two CPUs here: allow 100 ms of TPDO silence before a drive counts
    # as lost (TPDO-loss detection itself is tested in-process with the rig's 5 cycles).
    rig = rig.replace(drives=dataclasses.replace(rig.drives, tpdo_timeout_cycles=25))
    bus = tr.open_bus_from_url(bus_url)
    d = Epos4Drives(bus, rig, sdo_timeout=SDO_TIMEOUT_BESIDE_REALTIME_S)
    d.bring_up(timeout=5.0)
    yield d
    d.shutdown()
    bus.shutdown()


def add_node(net: canopen.Network, node_id: int, *eds: str) -> canopen.RemoteNode:
    """``net.add_node`` with the SDO timeout of a client beside the real-time tests."""
    node = net.add_node(node_id, *eds)
    node.sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT_BESIDE_REALTIME_S
    return node


@pytest.fixture
def side_channel(bus_url):
    """A second client on the bus (the test's hand on the emulator's SDO objects)."""
    bus = tr.open_bus_from_url(bus_url)
    net = canopen.Network(bus)
    net.notifier = can.Notifier(bus, net.listeners, 0.02)
    yield net
    net.notifier.stop()
    bus.shutdown()


def cycles(drv: Epos4Drives, n: int, targets=None, until=None) -> int:
    period = drv.cycle_ms / 1000.0
    next_t = time.monotonic()
    for k in range(n):
        drv.poll()
        if until is not None and until():
            return k
        drv.tick(targets)
        next_t = max(next_t + period, time.monotonic())  # no catch-up bursts after a stall
        time.sleep(max(0.0, next_t - time.monotonic()))
    drv.poll()
    return n


def test_four_drives_enabled_and_following_targets(drv, side_channel, rig):
    assert drv.all_enabled
    targets = [0.4, -0.4, 0.2, 0.0]
    cycles(drv, 60, targets)
    assert drv.position_mm == pytest.approx(targets, abs=1e-4)
    node = add_node(side_channel, 3, str(EDS_PATH))
    assert node.sdo[0x607A].raw == round(0.2 * rig.drives.counts_per_mm)
    assert node.sdo[0x6061].raw == 8
    assert not drv.safe_state


def test_injected_fault_is_named_and_reset(drv, side_channel):
    cycles(drv, 3, [0, 0, 0, 0])
    add_node(side_channel, 2).sdo.download(0x5FFE, 0, struct.pack("<H", 0x2310))
    cycles(drv, 100, [0, 0, 0, 0], until=lambda: drv.safe_state)
    assert drv.safe_state
    assert drv.fault[1] is not None and drv.fault[1].code == 0x2310
    assert "overcurrent error" in drv.safe_reason
    cycles(drv, 5)
    assert drv.state[1] == State.FAULT
    drv.enable(timeout=3.0)
    assert drv.all_enabled


def test_following_error_raises_emcy_by_name(drv):
    cycles(drv, 3, [0, 0, 0, 0])
    cycles(drv, 100, [0, 0, 0, 8.0], until=lambda: drv.safe_state)
    assert drv.fault[3] is not None and drv.fault[3].name == "following error"
    drv.enable(timeout=3.0)
    assert drv.all_enabled


def test_stopped_heartbeat_is_detected(drv, side_channel):
    cycles(drv, 3, [0, 0, 0, 0])
    node = add_node(side_channel, 1)
    node.sdo.download(0x5FFF, 0, b"\x01")  # the emulator's heartbeat mute object
    n = cycles(drv, drv.heartbeat_limit + 60, [0, 0, 0, 0], until=lambda: drv.lost[0])
    assert drv.lost[0].startswith("no heartbeat")
    assert n <= drv.heartbeat_limit + 1
    assert "node 1 lost" in drv.safe_reason
    assert drv.lost[1:] == ["", "", ""]
    node.sdo.download(0x5FFF, 0, b"\x00")


def test_sdo_abort_reported_clearly(drv):
    with pytest.raises(SdoConfigError, match=r"node 4: SDO read 0x6041:07 .*0x06090011 \(sub"):
        drv.read_object(4, 0x6041, 7)
