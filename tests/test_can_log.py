"""firmware_bridge.can_log: frames sent and received through a LoggedBus end up in a candump-style
file python-can reads back; overflow is counted; a killed process keeps what was flushed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from firmware_bridge.can_log import (
    CanLog,
    CanLogError,
    LoggedBus,
    can_log_counts,
    channel_name,
    cob_kind,
    read_can_log,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def buses(request):
    """Two python-can virtual buses on one channel: ours (logged) and the drives' side."""
    name = f"canlog-{request.node.name}"
    ours = can.Bus(interface="virtual", channel=name)
    theirs = can.Bus(interface="virtual", channel=name)
    yield ours, theirs
    ours.shutdown()
    theirs.shutdown()


def _recv_all(bus, n: int) -> list[can.Message]:
    got = []
    deadline = time.monotonic() + 5.0
    while len(got) < n and time.monotonic() < deadline:
        m = bus.recv(0.1)
        if m is not None:
            got.append(m)
    return got


def test_sent_and_received_frames_are_logged_and_read_back(tmp_path, buses):
    ours, theirs = buses
    path = tmp_path / "can.log"
    log = CanLog(path, channel="can0")
    bus = LoggedBus(ours, log)
    rpdo = can.Message(arbitration_id=0x201, data=bytearray(b"\x0f\x00\xe8\x03\x00\x00"),
                       is_extended_id=False)
    bus.send(rpdo)
    rpdo.data[0] = 0x06  # the drives reuse prebuilt frames: the log keeps what was sent
    bus.send(rpdo)
    bus.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
    theirs.send(can.Message(arbitration_id=0x181, data=b"\x37\x06\x10\x27\x00\x00",
                            is_extended_id=False))
    theirs.send(can.Message(arbitration_id=0x1ABCDE, data=b"\x01", is_extended_id=True))
    assert len(_recv_all(bus, 2)) == 2
    assert bus.recv(0.0) is None
    assert bus.channel_info == ours.channel_info  # everything else is the wrapped bus's
    log.close()
    msgs = list(can.LogReader(path))
    assert [(m.arbitration_id, bytes(m.data), m.is_rx) for m in msgs] == [
        (0x201, b"\x0f\x00\xe8\x03\x00\x00", False), (0x201, b"\x06\x00\xe8\x03\x00\x00", False),
        (0x080, b"", False), (0x181, b"\x37\x06\x10\x27\x00\x00", True), (0x1ABCDE, b"\x01", True)]
    assert [m.is_extended_id for m in msgs] == [False, False, False, False, True]
    assert {m.channel for m in msgs} == {"can0"}
    assert log.stats() == {"file": "can.log", "channel": "can0", "frames": 5, "tx": 3, "rx": 2,
                           "dropped": 0, "complete": True, "ring_capacity": log.capacity}
    assert path.read_text().splitlines()[2].endswith(" 080# T")
    counts = can_log_counts(path)
    assert counts == {"total": 5, "tx": 3, "rx": 2, "bad_lines": 0, "RPDO1": 2, "SYNC": 1,
                      "TPDO1": 1, "other": 1}


def test_frames_are_written_in_time_order(tmp_path):
    """A received frame enters the ring after frames sent later than its receive time."""
    path = tmp_path / "can.log"
    now = time.time()
    with CanLog(path) as log:
        log.put(can.Message(arbitration_id=0x080, data=b""), tx=True, t_s=now - 0.002)
        log.put(can.Message(arbitration_id=0x201, data=b"\x0f\x00"), tx=True, t_s=now)
        log.put(can.Message(arbitration_id=0x181, data=b"\x37\x06", timestamp=now - 0.001),
                tx=False)
    ids = [m.arbitration_id for m in read_can_log(path)]
    assert ids == [0x080, 0x181, 0x201]


def test_a_full_ring_drops_and_counts(tmp_path):
    log = CanLog(tmp_path / "can.log", capacity=8, write_interval_s=1.0, fsync_interval_s=1.0)
    msg = can.Message(arbitration_id=0x080, data=b"")
    results = [log.put(msg, tx=True) for _ in range(20)]
    log.close()
    assert results.count(False) == 12 and log.dropped == 12
    stats = log.stats()
    assert stats["frames"] == 8 and stats["dropped"] == 12 and not stats["complete"]
    assert len(list(read_can_log(tmp_path / "can.log"))) == 8
    fd = CanLog(tmp_path / "fd.log")
    assert not fd.put(can.Message(arbitration_id=0x123, data=bytes(12), is_fd=True), tx=True)
    fd.close()
    assert fd.dropped == 1 and not fd.stats()["complete"]


_CHILD = """
import os, signal, sys, time
import can
from firmware_bridge.can_log import CanLog
log = CanLog(sys.argv[1], write_interval_s=0.05, fsync_interval_s=0.1)
msg = can.Message(arbitration_id=0x181, data=bytearray(6))
for k in range(100):
    msg.data[0] = k
    log.put(msg, tx=False, t_s=time.time())
deadline = time.monotonic() + 10
while log.written < 100 and time.monotonic() < deadline:
    time.sleep(0.01)
print("FLUSHED", log.written, flush=True)
for k in range(50):
    log.put(msg, tx=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_a_killed_process_keeps_the_frames_flushed_before(tmp_path):
    path = tmp_path / "can.log"
    res = subprocess.run([sys.executable, "-c", _CHILD, str(path)], cwd=ROOT,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == -signal.SIGKILL, res.stderr
    assert "FLUSHED 100" in res.stdout
    msgs = list(read_can_log(path))
    assert [m.data[0] for m in msgs] == list(range(100))  # the flushed ones, whole and in order
    assert all(m.is_rx for m in msgs)


def test_a_partial_last_line_is_skipped(tmp_path):
    path = tmp_path / "can.log"
    path.write_text("(1.000000) can0 080# T\n(1.000100) can0 181#3706 R\n(1.0002) can0 18")
    assert [m.arbitration_id for m in read_can_log(path)] == [0x080, 0x181]
    assert can_log_counts(path)["total"] == 2
    path.write_text("(1.000000) can0 080# T\nnot a frame\n")
    assert can_log_counts(path)["bad_lines"] == 1


def test_bad_arguments_are_refused_with_the_reason(tmp_path):
    with pytest.raises(CanLogError, match="capacity = 0"):
        CanLog(tmp_path / "a.log", capacity=0)
    with pytest.raises(CanLogError, match="write_interval_s"):
        CanLog(tmp_path / "b.log", write_interval_s=2.0, fsync_interval_s=1.0)
    with pytest.raises(CanLogError, match="one word"):
        CanLog(tmp_path / "c.log", channel="can 0")
    (tmp_path / "d.log").write_text("")
    with pytest.raises(CanLogError, match="already exists"):
        CanLog(tmp_path / "d.log")
    with pytest.raises(CanLogError, match="cannot create"):
        CanLog(tmp_path / "missing" / "e.log")
    assert not (tmp_path / "a.log").exists()


def test_cob_ids_and_channel_names():
    assert [cob_kind(i) for i in (0x000, 0x080, 0x081, 0x181, 0x283, 0x201, 0x584, 0x604,
                                  0x701, 0x7E5, 0x100)] == [
        "NMT", "SYNC", "EMCY", "TPDO1", "TPDO2", "RPDO1", "SDO reply", "SDO request",
        "heartbeat", "other", "other"]
    assert channel_name("socketcan", "can1") == "can1"
    assert channel_name("remote", "127.0.0.1:5000") == "remote"


def test_report_line_counts_the_log_and_flags_an_incomplete_capture(tmp_path):
    from tdcr.runs import can_log_line

    assert can_log_line({}, tmp_path) is None  # an older run without a CAN log
    path = tmp_path / "can.log"
    path.write_text("(1.000000) can0 080# T\n(1.000100) can0 181#3706 R\n"
                    "(1.000200) can0 182#3706 R\n")
    line = can_log_line({"can_log": {"dropped": 0, "complete": True}}, tmp_path)
    assert line == ("can.log: 3 frames (1 sent, 2 received; SYNC 1, TPDO1 2); "
                    "complete (no frame dropped)")
    line = can_log_line({"can_log": {"dropped": 7, "complete": False}}, tmp_path)
    assert line.endswith("INCOMPLETE: 7 frames dropped by the capture")
