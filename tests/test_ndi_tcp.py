"""The NDI client over TCP (a Vega on Ethernet, ``tcp://HOST[:PORT]``) against the emulated
tracker's TCP side, on real sockets on 127.0.0.1: bring-up without COMM or break, tool loading,
BX and TX frames, the pipelined loop calls; a refused, a closed and a second connection; the
port strings and the rig file's check of them."""

from __future__ import annotations

import contextlib
import socket
import time

import numpy as np
import pytest

from controller.rig_config import RigConfigError, load_rig
from firmware_bridge.ndi import default_rom_path
from firmware_bridge.ndi.client import NdiClient, connect_from_rig
from firmware_bridge.ndi.protocol import HandleStatus, NdiTimeout
from firmware_bridge.ndi.tcp import (
    DEFAULT_TCP_PORT,
    LOST_AFTER_S,
    TcpLine,
    format_tcp_port,
    is_tcp_port,
    parse_tcp_port,
)
from simulator.ndi_emulator import EmulatorProcess, NdiEmulator

pytestmark = pytest.mark.xdist_group("ndi_tcp")

RADIUS_MM = 50.0


@pytest.fixture(scope="module")
def emulator():
    """One emulator process for the module, serving its pty and TCP on a free port."""
    with EmulatorProcess("--tcp", "0", "--radius-mm", str(RADIUS_MM), "--hide-period-s", "1.0",
                         "--hide-s", "0.3") as emu:
        yield emu
    counters = emu.counters()
    assert counters["tcp_connections"] > 0 and counters["internal_errors"] == 0
    assert counters["garbled"] == 0  # no COMM went over TCP to change the serial line's speed


@contextlib.contextmanager
def _in_process_emulator():
    """An emulator serving from a thread (the client here never holds the GIL waiting)."""
    emu = NdiEmulator(tcp_port=0)
    emu.start()
    try:
        yield emu
    finally:
        emu.close()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_port_strings():
    assert is_tcp_port("tcp://vega.local") and is_tcp_port("TCP://10.0.0.5:8765")
    assert not is_tcp_port("/dev/ttyUSB0") and not is_tcp_port("/tmp/tcp://x")
    assert DEFAULT_TCP_PORT == 8765  # the Vega's
    assert parse_tcp_port("tcp://vega.local") == ("vega.local", 8765)
    assert parse_tcp_port("tcp://10.0.0.5:9000/") == ("10.0.0.5", 9000)
    assert parse_tcp_port("tcp://[fe80::1]:8765") == ("fe80::1", 8765)
    assert format_tcp_port("fe80::1", 8765) == "tcp://[fe80::1]:8765"
    for bad, why in [("tcp://h:x", "bad port"), ("tcp://h:0", "not in 1..65535"),
                     ("tcp://h:70000", "bad port"), ("tcp://h:", "empty port"),
                     ("tcp://:8765", "no host"), ("tcp://h:8765/api", "only a host")]:
        with pytest.raises(ValueError, match=why):
            parse_tcp_port(bad)
    with pytest.raises(ValueError, match=r"tracker port 'tcp://h:x': bad port"):
        NdiClient("tcp://h:x")


def test_the_rig_file_checks_the_tracker_port():
    assert load_rig(overrides={"tracker": {"port": "tcp://192.168.1.20"}}).tracker.port == \
        "tcp://192.168.1.20"
    for port, why in [("tcp://192.168.1.20:http", "bad port"), ("tcp://vega:0", "1..65535"),
                      ("udp://vega:8765", "a serial device path"), ("", "serial")]:
        with pytest.raises(RigConfigError, match=r"tracker\.port") as info:
            load_rig(overrides={"tracker": {"port": port}})
        assert why in str(info.value)


def test_bring_up_tool_and_frames_over_tcp(emulator):
    with NdiClient(emulator.tcp) as client:
        assert client.tcp and client.baud == 0
        client.connect(230400)  # INIT only: no COMM, no break over Ethernet
        assert client.baud == 0
        assert "Freeze Tag:" in client.version()
        handle = client.load_tool(default_rom_path())
        client.start_tracking()
        for mode in ("BX", "TX"):
            frames, positions = [], []
            deadline = time.monotonic() + 3.0
            while len(positions) < 10 and time.monotonic() < deadline:
                sample = client.read_frame(mode)
                assert sample.reply.binary == (mode == "BX")
                state = sample.reply.handle(handle)
                frames.append(state.frame_number)
                if state.status == HandleStatus.VALID:
                    positions.append(state.position_mm)
                time.sleep(0.02)
            assert len(positions) >= 10, mode
            assert frames == sorted(frames) and frames[-1] > frames[0]
            r = np.linalg.norm(np.array(positions)[:, :2], axis=1)
            np.testing.assert_allclose(r, RADIUS_MM, atol=0.02)
        # the control loop's calls: poll what came, ask for more, never wait
        got = []
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            sample = client.poll()
            client.request("BX")
            if sample is not None:
                got.append(sample.reply.handle(handle).frame_number)
            time.sleep(0.004)
        assert len(got) > 20 and got == sorted(got)
        assert client.stats.crc_errors == client.stats.timeouts == 0
        client.read_frame("BX")  # settles the request in flight
        client.reset()  # the RESET command: no break on Ethernet
        client.connect()
        assert client.port_handles("04") == []  # the reset dropped the tool
        with pytest.raises(ValueError, match="no baud rate"):
            client.set_baud(115200)


def test_connect_from_rig_over_tcp(emulator):
    rig = load_rig(overrides={"tracker": {"port": emulator.tcp}})
    client, tools = connect_from_rig(rig)
    try:
        assert client.tcp and client.request_timeout_s == rig.tracker.request_timeout_s
        assert client.read_frame("BX").reply.handle(tools.tip) is not None
        client.stop_tracking()
    finally:
        client.close()


def test_connection_refused_names_the_address():
    port = _free_port()  # nothing listens there now
    with pytest.raises(ConnectionRefusedError) as info:
        NdiClient(f"tcp://127.0.0.1:{port}")
    assert str(info.value) == (f"tracker at tcp://127.0.0.1:{port}: connection refused (is the "
                               "Vega on and at that address?)")
    assert isinstance(info.value, OSError)  # what the loop's tracker link re-opens after


def test_a_connection_nobody_takes_times_out():
    """A listener whose accept queue is full drops the SYN, as a host that is not there:
    the connection times out with the address in the message."""
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(0)
        url = f"tcp://127.0.0.1:{server.getsockname()[1]}"
        fillers = []
        try:
            for _ in range(8):  # fill the queue (its length is the backlog + 1 on Linux)
                s = socket.socket()
                s.settimeout(0.2)
                try:
                    s.connect(server.getsockname())
                except OSError:
                    s.close()
                    break
                fillers.append(s)
            else:
                pytest.skip("this kernel accepts every connection into the queue")
            with pytest.raises(TimeoutError, match=rf"tracker at {url}: no answer to the "
                               r"connection within 0.3 s"):
                TcpLine(url, connect_timeout_s=0.3)
        finally:
            for s in fillers:
                s.close()


def test_the_line_notices_a_dead_peer_and_sends_at_once(emulator):
    line = TcpLine(emulator.tcp)
    try:
        sock = socket.socket(fileno=line.fileno())
        try:
            assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)
            assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE)
            if hasattr(socket, "TCP_USER_TIMEOUT"):
                assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_USER_TIMEOUT) == \
                    int(LOST_AFTER_S * 1000)
        finally:
            sock.detach()
    finally:
        line.close()
    t0 = time.monotonic()
    line.close()  # closing never waits (pyserial's socket:// sleeps 0.3 s here)
    assert not line.is_open and time.monotonic() - t0 < 0.1


def test_a_closed_connection_is_the_lost_line_oserror_and_the_port_comes_back():
    """``unplug`` closes the client's connection (a pulled Ethernet cable, a Vega switched
    off): the loop's next poll or request raises OSError, the path the tracker link re-opens
    after; meanwhile connections are refused; after ``replug`` the same address answers."""
    with _in_process_emulator() as emu:
        url = emu.tcp_url
        client = NdiClient(url)
        client.connect()
        handle = client.load_tool(default_rom_path())
        client.start_tracking()
        assert client.read_frame("BX").reply.handle(handle) is not None
        emu.close()  # unplug
        with pytest.raises(OSError, match=r"closed the connection|failed"):
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                client.poll()
                client.request("BX")
                time.sleep(0.004)
        client.close()
        with pytest.raises(ConnectionRefusedError):
            NdiClient(url)
        emu.start()  # replug: the same port
        assert emu.tcp_url == url
        with NdiClient(url) as again:
            again.connect()
            assert "Freeze Tag:" in again.version()


def test_one_tcp_client_at_a_time_and_the_pty_beside_it():
    with _in_process_emulator() as emu, NdiClient(emu.tcp_url) as first:
        first.connect()
        with NdiClient(emu.tcp_url, timeout_s=0.5) as second, \
                pytest.raises((OSError, NdiTimeout)):
            second.connect()
        assert emu.counters["tcp_refused"] == 1
        assert first.command("BEEP", "1") == "1"  # the first is served on
        with NdiClient(emu.path) as serial:  # the same tracker on its serial line
            serial.connect(115200)
            assert serial.command("BEEP", "1") == "1"
        assert first.command("BEEP", "1") == "1"


def test_doctor_style_reconnect_right_after_close_is_served():
    """A client that closes and connects again at once (the doctor's reachability check, then
    its INIT) is served, not refused as a second client."""
    with _in_process_emulator() as emu:
        for _ in range(5):
            TcpLine(emu.tcp_url).close()
            with NdiClient(emu.tcp_url) as client:
                client.connect()
        assert emu.counters["tcp_refused"] == 0


def test_emulator_tcp_port_is_checked():
    with pytest.raises(ValueError, match="tcp_port"):
        NdiEmulator(tcp_port=70000)
