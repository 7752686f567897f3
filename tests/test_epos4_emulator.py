"""Emulated EPOS4 nodes over python-can's virtual bus, probed by canopen as a client."""

from __future__ import annotations

import itertools
import struct
import time

import can
import canopen
import pytest
from _sim import SDO_TIMEOUT_BESIDE_REALTIME_S
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_bridge import epos4_od as eod
from firmware_bridge.cia402 import State
from firmware_bridge.emcy import parse_emcy
from simulator.epos4_emulator import Epos4EmulatorGroup

_names = itertools.count()


class Rig:
    """Emulator group + a canopen client network + a raw frame tap on one virtual channel."""

    def __init__(self) -> None:
        ch = f"emu{next(_names)}"
        self.emu_bus = can.Bus(interface="virtual", channel=ch)
        self.cli_bus = can.Bus(interface="virtual", channel=ch)
        self.tap = can.Bus(interface="virtual", channel=ch)
        self.sync_calls = 0
        self.group = Epos4EmulatorGroup(self.emu_bus, (1, 2), on_sync=self._on_sync)
        self.hook = None
        self.net = canopen.Network(self.cli_bus)
        self.net.notifier = can.Notifier(self.cli_bus, self.net.listeners, 0.02)
        self.nodes = {n: self.net.add_node(n, str(eod.EDS_PATH)) for n in (1, 2)}
        for node in self.nodes.values():
            node.sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT_BESIDE_REALTIME_S
        self.group.start()

    def _on_sync(self) -> None:
        self.sync_calls += 1
        if self.hook:
            self.hook()

    def send(self, cob: int, data: bytes) -> None:
        self.cli_bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))

    def expect(self, cob: int, timeout: float = 1.0) -> can.Message:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = self.tap.recv(0.05)
            if msg is not None and msg.arbitration_id == cob:
                return msg
        raise AssertionError(f"no frame 0x{cob:03X} within {timeout} s")

    def drain(self) -> None:
        while self.tap.recv(0) is not None:
            pass

    def close(self) -> None:
        self.group.stop()
        self.net.notifier.stop()
        for b in (self.emu_bus, self.cli_bus, self.tap):
            b.shutdown()


@pytest.fixture
def emu():
    r = Rig()
    yield r
    r.close()


def _abort(node, index, sub, value=None):
    with pytest.raises(canopen.SdoAbortedError) as info:
        if value is None:
            node.sdo.upload(index, sub)
        else:
            node.sdo.download(index, sub, value)
    return info.value.code


def test_power_on_boots_to_pre_operational_and_nmt_reset_reboots(emu):
    assert all(n.nmt_state == 0x7F for n in emu.group.nodes)
    emu.drain()
    emu.send(0x000, bytes([0x81, 2]))  # reset node 2
    assert bytes(emu.expect(0x702).data) == b"\x00"
    emu.send(0x000, bytes([0x01, 0]))
    time.sleep(0.05)
    assert [n.nmt_state for n in emu.group.nodes] == [0x05, 0x05]


def test_sdo_abort_codes(emu):
    node = emu.nodes[1]
    assert _abort(node, 0x2000, 0) == 0x06020000          # unknown object
    assert _abort(node, 0x1018, 9) == 0x06090011          # unknown sub-index
    assert _abort(node, 0x6041, 0, b"\x00\x00") == 0x06010002  # read-only
    assert _abort(node, 0x6060, 0, b"\x07") == 0x06090030      # unsupported mode
    assert _abort(node, 0x6040, 0, b"\x00") == 0x06070010      # wrong length
    assert _abort(node, 0x1A00, 1, struct.pack("<I", 0x60640020)) == 0x08000022  # PDO valid
    assert node.sdo[0x1018][1].raw == eod.MAXON_VENDOR_ID
    assert node.sdo[0x1008].raw == "EPOS4"  # segmented upload


def test_pdo_mapping_rules(emu):
    node = emu.nodes[1]
    node.sdo[0x1A01][0].raw = 0  # TPDO2 is disabled by default: mapping may change
    assert _abort(node, 0x1A01, 1, struct.pack("<I", 0x60650020)) == 0x06040041  # not mappable
    assert _abort(node, 0x1A01, 1, struct.pack("<I", 0x60410020)) == 0x06040043  # wrong size
    for i, entry in enumerate((0x60640020, 0x30D10120, 0x60410010), 1):
        node.sdo[0x1A01][i].raw = entry
    assert _abort(node, 0x1A01, 0, b"\x03") == 0x06040042  # 10 bytes > 8
    assert _abort(node, 0x1A01, 0, b"\x09") == 0x06090031


def test_default_mapping_then_remap_is_honoured(emu):
    node = emu.nodes[2]
    emu.group[2].actual_counts = 4321
    emu.drain()
    emu.send(0x000, bytes([0x01, 2]))
    # EPOS4 default TPDO1 is {6041}, event-driven (type 255): sent when the statusword changes
    msg = emu.expect(0x182)
    assert len(msg.data) == 2
    assert struct.unpack("<H", msg.data)[0] == emu.group[2].statusword
    emu.drain()
    emu.send(0x080, b"")
    with pytest.raises(AssertionError):  # ... and not on SYNC
        emu.expect(0x182, 0.2)
    node.sdo[0x6040].raw = 0x06  # shutdown: the statusword changes, the TPDO goes out
    assert struct.unpack("<H", emu.expect(0x182).data)[0] & 0x6F == 0x21
    emu.send(0x000, bytes([0x80, 2]))  # back to pre-operational for remapping
    time.sleep(0.02)
    node.sdo[0x1800][1].raw = 0x80000182
    node.sdo[0x1A00][0].raw = 0
    node.sdo[0x1A00][1].raw = 0x60640020
    node.sdo[0x1A00][2].raw = 0x60410010
    node.sdo[0x1A00][0].raw = 2
    node.sdo[0x1800][2].raw = 1
    node.sdo[0x1800][1].raw = 0x182
    emu.send(0x000, bytes([0x01, 2]))
    time.sleep(0.02)
    emu.drain()
    emu.send(0x080, b"")
    pos, sw = struct.unpack("<iH", emu.expect(0x182).data)
    assert pos == 4321
    assert sw == emu.group[2].statusword


def _operational_with_rpdo(emu, node_id=1):
    """Map RPDO1 {6040, 607A} synchronous and TPDO1 {6041, 6064}, start the node."""
    node = emu.nodes[node_id]
    node.sdo[0x1400][1].raw = 0x80000200 + node_id
    node.sdo[0x1600][0].raw = 0
    node.sdo[0x1600][1].raw = 0x60400010
    node.sdo[0x1600][2].raw = 0x607A0020
    node.sdo[0x1600][0].raw = 2
    node.sdo[0x1400][2].raw = 1
    node.sdo[0x1400][1].raw = 0x200 + node_id
    node.sdo[0x1800][1].raw = 0x80000180 + node_id
    node.sdo[0x1A00][0].raw = 0
    node.sdo[0x1A00][1].raw = 0x60410010
    node.sdo[0x1A00][2].raw = 0x60640020
    node.sdo[0x1A00][0].raw = 2
    node.sdo[0x1800][2].raw = 1
    node.sdo[0x1800][1].raw = 0x180 + node_id
    node.sdo[0x6060].raw = 8
    node.sdo[0x6065].raw = 1000
    emu.send(0x000, bytes([0x01, node_id]))
    time.sleep(0.02)


def _cycle(emu, node_id, cw, target):
    emu.drain()
    emu.send(0x200 + node_id, struct.pack("<Hi", cw, target))
    emu.send(0x080, b"")
    return struct.unpack("<Hi", emu.expect(0x180 + node_id).data)


def test_rpdo_applies_on_sync_and_hook_runs_before_tpdo(emu):
    _operational_with_rpdo(emu)
    drive = emu.group[1]
    for cw in (0x06, 0x07, 0x0F):
        _cycle(emu, 1, cw, 0)
    assert drive.enabled
    emu.hook = lambda: setattr(drive, "actual_counts", drive.target_counts - 5)
    sw, pos = _cycle(emu, 1, 0x0F, 500)
    assert drive.target_counts == 500
    assert pos == 495  # the TPDO carries what the hook wrote during this SYNC
    assert sw & 0x6F == 0x27
    # an RPDO without SYNC is kept, not applied
    emu.send(0x201, struct.pack("<Hi", 0x0F, 600))
    time.sleep(0.05)
    assert drive.target_counts == 500


def test_following_error_faults_with_emcy_then_resets(emu):
    _operational_with_rpdo(emu)
    drive = emu.group[1]
    for cw in (0x06, 0x07, 0x0F):
        _cycle(emu, 1, cw, 0)
    emu.drain()
    emu.send(0x201, struct.pack("<Hi", 0x0F, 5000))  # actual stays at 0: error 5000 > 1000
    emu.send(0x080, b"")
    emcy = parse_emcy(1, emu.expect(0x081).data)
    assert emcy.code == 0x8611 and emcy.name == "following error"
    assert drive.state == State.FAULT
    assert emu.nodes[1].sdo[0x603F].raw == 0x8611
    sw, _ = _cycle(emu, 1, 0x00, 0)
    assert sw & 0x4F == 0x08 and sw & 0x2000  # fault, following error bit
    emu.drain()
    emu.send(0x201, struct.pack("<Hi", 0x80, 0))
    emu.send(0x080, b"")
    assert parse_emcy(1, emu.expect(0x081).data).is_reset
    assert drive.state == State.SWITCH_ON_DISABLED


def test_software_limit_faults(emu):
    _operational_with_rpdo(emu)
    emu.nodes[1].sdo[0x607D][1].raw = -100
    emu.nodes[1].sdo[0x607D][2].raw = 100
    for cw in (0x06, 0x07, 0x0F):
        _cycle(emu, 1, cw, 0)
    emu.drain()
    emu.send(0x201, struct.pack("<Hi", 0x0F, 101))
    emu.send(0x080, b"")
    assert parse_emcy(1, emu.expect(0x081).data).code == 0x8A82
    assert emu.group[1].state == State.FAULT


def test_heartbeat_producer_and_mute(emu):
    emu.nodes[1].sdo[0x1017].raw = 20
    emu.drain()
    t0 = time.monotonic()
    beats = 0
    while time.monotonic() - t0 < 0.3:
        msg = emu.tap.recv(0.05)
        beats += msg is not None and msg.arbitration_id == 0x701
    assert 3 <= beats <= 20  # ~15 expected in 0.3 s; loose bounds, this is not a timing test
    emu.nodes[1].sdo.download(0x5FFF, 0, b"\x01")
    time.sleep(0.05)
    emu.drain()
    with pytest.raises(AssertionError):
        emu.expect(0x701, 0.2)


def test_heartbeat_consumer_timeout_faults(emu):
    emu.nodes[2].sdo[0x1016][1].raw = 0x7F << 16 | 50  # master 0x7F, 50 ms
    emu.send(0x000, bytes([0x01, 2]))
    emu.send(0x77F, b"\x05")  # first heartbeat arms the consumer
    emu.drain()
    emcy = parse_emcy(2, emu.expect(0x082, 1.0).data)
    assert emcy.code == 0x8130 and "heartbeat" in emcy.name
    assert emu.group[2].state == State.FAULT


frames = st.lists(st.tuples(st.sampled_from([0x000, 0x080, 0x201, 0x202, 0x301, 0x601, 0x602,
                                               0x77F, 0x701, 0x123]),
                            st.binary(max_size=8)), max_size=25)


@pytest.fixture(scope="module")
def idle_group():
    bus = can.Bus(interface="virtual", channel=f"fuzz{next(_names)}")
    yield Epos4EmulatorGroup(bus, (1, 2))  # not started: frames are handled in this thread
    bus.shutdown()


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frames=frames)
def test_arbitrary_frames_never_crash_the_emulator(idle_group, frames):
    idle_group.power_on()  # reset both nodes: every example starts from boot
    for cob, data in frames:
        idle_group.handle(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
    idle_group.service()
    for node in idle_group.nodes:
        assert node.state in State
        assert node.nmt_state in (0x00, 0x04, 0x05, 0x7F)


def test_injected_fault_over_sdo(emu):
    emu.drain()
    emu.nodes[1].sdo.download(0x5FFE, 0, struct.pack("<H", 0x2310))
    assert parse_emcy(1, emu.expect(0x081).data).name == "overcurrent error"
