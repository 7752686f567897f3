"""NDI client against the emulated tracker running in its own process on a pty."""

from __future__ import annotations

import time

import numpy as np
import pytest

from firmware_bridge.ndi import default_rom_path
from firmware_bridge.ndi.client import NdiClient, connect_from_rig
from firmware_bridge.ndi.protocol import (
    PORT_ENABLED,
    PORT_INITIALIZED,
    HandleStatus,
    NdiErrorReply,
    NdiTimeout,
)
from simulator.ndi_emulator import EmulatorProcess

# one worker runs the module (pytest-xdist, loadgroup): its emulator fixture starts once and its
# teardown check sees the commands of every test (split over two workers, one worker's share
# was a test that sends none, and the check failed)
pytestmark = pytest.mark.xdist_group("ndi_client")

RADIUS_MM = 50.0


@pytest.fixture(scope="module")
def emulator():
    """One emulator process for the module: marker hidden 0.3 s of every 1 s."""
    with EmulatorProcess("--radius-mm", str(RADIUS_MM), "--hide-period-s", "1.0",
                         "--hide-s", "0.3", "--oov-period-s", "1.7", "--oov-s", "0.3") as emu:
        yield emu
    counters = emu.counters()
    assert counters["commands"] > 0 and counters["internal_errors"] == 0


@pytest.fixture
def tracking(emulator):
    """A client connected at 230400 baud with the placeholder tool loaded and tracking."""
    client = NdiClient(emulator.path, timeout_s=1.0)
    client.connect(230400)
    handle = client.load_tool(default_rom_path())
    client.start_tracking()
    yield client, handle
    client.stop_tracking()
    client.close()


def test_full_bring_up(emulator):
    with NdiClient(emulator.path) as client:
        client.connect(115200)
        assert client.baud == 115200
        assert "Freeze Tag:" in client.version()
        assert client.api_revision().count(".") == 2
        handle = client.load_tool(default_rom_path())
        (entry,) = client.port_handles("04")
        assert entry[0] == handle and entry[1] & PORT_ENABLED and entry[1] & PORT_INITIALIZED
        with pytest.raises(NdiErrorReply) as info:
            client.read_frame("BX")  # not tracking yet
        assert info.value.code == 0x0C and "mode" in info.value.name
        assert client.stats.error_replies == 1


def test_reconnect_after_baud_mismatch_uses_a_break(emulator):
    """A first client leaves the tracker at 230400; a second one at 9600 must reset it."""
    first = NdiClient(emulator.path)
    first.connect(230400)
    first.close()  # pyserial restores nothing: the pty stays at 230400 like the tracker
    with NdiClient(emulator.path) as second:
        # INIT at 9600 goes unanswered -> break -> RESETBE6F -> INIT; without the emulator
        # recognising the break, reset() would time out here.
        second.connect(115200)
        assert second.baud == 115200
        assert "Freeze Tag:" in second.version()


@pytest.mark.parametrize("mode", ["BX", "TX"])
def test_tracking_frames_increase_and_lie_on_the_circle(tracking, mode):
    client, handle = tracking
    frames, positions = [], []
    deadline = time.monotonic() + 3.0
    while len(positions) < 20 and time.monotonic() < deadline:
        sample = client.read_frame(mode)
        state = sample.reply.handle(handle)
        assert sample.reply.binary == (mode == "BX")
        assert sample.received_s >= sample.request_s
        frames.append(state.frame_number)
        if state.status == HandleStatus.VALID:
            positions.append(state.position_mm)
            assert np.linalg.norm(state.quaternion) == pytest.approx(1.0, abs=2e-4)
        time.sleep(0.02)
    assert len(positions) >= 20
    assert frames == sorted(frames)
    assert frames[-1] > frames[0]
    r = np.linalg.norm(np.array(positions)[:, :2], axis=1)
    np.testing.assert_allclose(r, RADIUS_MM, atol=0.02)
    np.testing.assert_allclose(np.array(positions)[:, 2], -1000.0, atol=0.01)  # circle's plane


def test_hidden_marker_and_out_of_volume_are_flagged(tracking):
    client, handle = tracking
    seen_missing = seen_valid = seen_oov = False
    deadline = time.monotonic() + 4.0
    while not (seen_missing and seen_valid and seen_oov) and time.monotonic() < deadline:
        state = client.read_frame("BX").reply.handle(handle)
        if state.missing:
            seen_missing = True
            assert state.position_mm is None and state.status == HandleStatus.MISSING
        else:
            seen_valid = True
        seen_oov |= state.out_of_volume
        time.sleep(0.01)
    assert seen_missing and seen_valid and seen_oov


def test_pipelined_request_and_poll_never_wait(tracking):
    client, _ = tracking
    before = (client.stats.crc_errors, client.stats.timeouts)
    got = []
    t_end = time.monotonic() + 0.6
    while time.monotonic() < t_end:  # a 250 Hz loop: poll what came, then ask for more
        sample = client.poll()
        client.request("BX")
        if sample is not None:
            got.append(sample.reply.handles[0].frame_number)
        time.sleep(0.004)
    assert len(got) > 20
    assert got == sorted(got) and got[-1] > got[0]
    assert (client.stats.crc_errors, client.stats.timeouts) == before
    client.read_frame("BX")  # settles the request in flight
    assert client.request("BX") is True
    assert client.request("BX") is False  # one request at most in flight: no second write
    assert client.outstanding


def test_missing_reply_times_out_in_blocking_calls(emulator):
    with NdiClient(emulator.path, timeout_s=0.3) as client:
        client.connect(115200)
        client._ser.baudrate = 9600  # our side now differs: the tracker drops our commands
        with pytest.raises(NdiTimeout, match="no complete reply"):
            client.command("BEEP", "1")
        client._ser.baudrate = 115200
        assert client.command("BEEP", "1") == "1"


@pytest.mark.parametrize("fault", ["--corrupt-every", "--truncate-every"])
def test_damaged_replies_are_rejected_counted_and_survived(fault):
    with EmulatorProcess(fault, "3") as emu, NdiClient(emu.path, timeout_s=0.2) as client:
        client.connect(115200)
        handle = client.load_tool(default_rom_path())
        client.start_tracking()
        good = 0
        t_end = time.monotonic() + 1.5
        while time.monotonic() < t_end:
            sample = client.poll()
            client.request("BX" if good % 2 else "TX")
            if sample is not None:
                assert sample.reply.handle(handle) is not None
                good += 1
            time.sleep(0.002)
        s = client.stats
        bad = s.crc_errors + s.truncated + s.framing_errors + s.timeouts
        assert good > 10 and bad > 3
        if fault == "--corrupt-every":
            assert s.crc_errors > 0
        else:
            assert s.truncated + s.timeouts > 0
        client.stop_tracking()
    counters = emu.counters()
    assert counters["corrupted" if fault == "--corrupt-every" else "truncated"] > 0


def test_rom_size_is_checked_before_upload(emulator):
    with NdiClient(emulator.path) as client, pytest.raises(ValueError, match=r"1\.\.1024"):
        client.load_tool(b"x" * 1025)


def test_connect_from_rig_uses_the_rig_file(emulator, rig):
    client, tools = connect_from_rig(rig, port=emulator.path)
    try:
        assert client.baud == rig.tracker.baud
        assert tools.reference is None and tools.frame == "tracker"
        assert client.read_frame("BX").reply.handle(tools.tip) is not None
        client.stop_tracking()
    finally:
        client.close()


def test_connect_from_rig_resends_tracking_requests_after_the_rig_files_timeout(emulator, rig):
    """Defect 6: set-up commands may wait (INIT takes seconds on a Polaris), the loop's
    tracking requests may not: they are counted and resent after tracker.request_timeout_s."""
    client, _ = connect_from_rig(rig, port=emulator.path)
    try:
        assert client.request_timeout_s == rig.tracker.request_timeout_s < client.timeout_s
        client.stop_tracking()
    finally:
        client.close()


def test_a_tracking_request_never_blocks_on_a_full_line():
    """Defect 6: nobody reads the line (a tracker that stopped taking bytes): the requests
    fill its buffer, and from then on request() returns at once, counting what it did not
    send, instead of waiting for the port's write timeout."""
    import os

    master, slave = os.openpty()
    try:
        client = NdiClient(os.ttyname(slave), request_timeout_s=1e-6)
        slowest = 0.0
        for _ in range(3000):
            t0 = time.perf_counter()
            client.request("BX")
            slowest = max(slowest, time.perf_counter() - t0)
            if client.stats.write_blocked > 3:
                break
        assert client.stats.write_blocked > 3, client.stats
        assert slowest < 0.05  # a blocking write would have waited its 1 s write timeout
        client.close()
    finally:
        os.close(master)
        os.close(slave)
