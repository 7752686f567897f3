"""firmware_bridge.igtl: the OpenIGTLink server over real sockets on 127.0.0.1, against pyigtl's own
independent client (``pyigtl.OpenIGTLinkClient``) and raw sockets for what no client should
send. Every wait polls for its condition, with a generous limit; nothing asserts on speed."""

from __future__ import annotations

import contextlib
import logging
import math
import socket
import threading
import time
from collections.abc import Callable

import numpy as np
import pyigtl
import pytest
from pyigtl.messages import MessageBase

from firmware_bridge.igtl import IgtlError, IgtlServer, parse_igtl_address
from firmware_bridge.igtl.messages import MAX_BODY_BYTES
from tests.tick_alloc import TICK_ALLOC_SLACK_BYTES, tick_alloc_bytes

HOST = "127.0.0.1"
WAIT_S = 5.0  # the limit of every wait: generous, a loaded VM stalls for tens of ms
LOGGER = "firmware_bridge.igtl"


def wait_until(cond: Callable[[], object], timeout: float = WAIT_S, what: str = "") -> object:
    """Poll ``cond`` until it is truthy (its value) or fail after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        got = cond()
        if got:
            return got
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout} s waiting for {what or cond}")
        time.sleep(0.005)


def translation(msg) -> list[float]:
    return [float(v) for v in np.asarray(msg.matrix)[:3, 3]]


def target_transform(x: float, y: float, z: float, name: str = "Target"):
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return pyigtl.TransformMessage(m, device_name=name)


class RawPeer:
    """A plain TCP client that parses what it receives with pyigtl (and can send anything)."""

    def __init__(self, port: int, rcvbuf: int | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf is not None:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.connect((HOST, port))
        self.sock.settimeout(0.02)
        self.port = self.sock.getsockname()[1]
        self.buf = bytearray()
        self.messages: list = []
        self.eof = False

    def pump(self) -> None:
        if self.eof:
            return
        try:
            data = self.sock.recv(65536)
        except TimeoutError:
            return
        except (ConnectionResetError, BrokenPipeError):
            self.eof = True
            return
        if not data:
            self.eof = True
            return
        self.buf += data
        while len(self.buf) >= MessageBase.IGTL_HEADER_SIZE:
            fields = MessageBase.parse_header(bytes(self.buf[:MessageBase.IGTL_HEADER_SIZE]))
            end = MessageBase.IGTL_HEADER_SIZE + fields["body_size"]
            if len(self.buf) < end:
                break
            msg = MessageBase.create_message(fields["message_type"])
            msg.unpack(fields, bytes(self.buf[MessageBase.IGTL_HEADER_SIZE:end]))
            del self.buf[:end]
            self.messages.append(msg)

    def wait_for(self, pred: Callable[[RawPeer], object], what: str = "") -> object:
        def step():
            self.pump()
            return pred(self)
        return wait_until(step, what=what)

    def named(self, name: str) -> list:
        return [m for m in self.messages if m.device_name == name]

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def server():
    srv = IgtlServer(HOST, 0, publish_hz=200.0)
    srv.start()
    yield srv
    srv.close()


@pytest.fixture
def peers():
    """Make clients: ``peers.igtl(port)`` (pyigtl) and ``peers.raw(port)``; all closed after."""
    made: list = []

    class Make:
        @staticmethod
        def igtl(port: int) -> pyigtl.OpenIGTLinkClient:
            c = pyigtl.OpenIGTLinkClient(host=HOST, port=port)
            made.append(c)
            return c

        @staticmethod
        def raw(port: int, rcvbuf: int | None = None) -> RawPeer:
            c = RawPeer(port, rcvbuf)
            made.append(c)
            return c

    yield Make
    for c in made:
        with contextlib.suppress(Exception):
            c.stop() if isinstance(c, pyigtl.OpenIGTLinkClient) else c.close()


def connected(server: IgtlServer, n: int) -> None:
    wait_until(lambda: server.stats.clients_connected == n, what=f"{n} clients connected")


def local_port(client: pyigtl.OpenIGTLinkClient) -> int:
    sock = wait_until(lambda: client.is_connected() and client.socket, what="pyigtl connects")
    return sock.getsockname()[1]


def send_target(client: pyigtl.OpenIGTLinkClient, msg) -> None:
    assert client.send_message(msg, wait=True)


# -- the address ---------------------------------------------------------------------------------

@pytest.mark.parametrize("text, expected", [
    ("18944", (HOST, 18944)),
    (" 18944\n", (HOST, 18944)),
    ("1", (HOST, 1)),
    ("127.0.0.1:18945", (HOST, 18945)),
    ("0.0.0.0:18944", ("0.0.0.0", 18944)),
    ("localhost:65535", ("localhost", 65535)),
    ("192.168.10.5:18944", ("192.168.10.5", 18944)),
])
def test_address_forms(text, expected):
    assert parse_igtl_address(text) == expected


@pytest.mark.parametrize("text, says", [
    ("", "empty OpenIGTLink address: give PORT (on 127.0.0.1) or HOST:PORT"),
    ("   ", "empty OpenIGTLink address"),
    ("igtl", "port 'igtl' is not a number"),
    ("18944x", "port '18944x' is not a number"),
    ("+18944", "port '+18944' is not a number"),
    ("-1", "port '-1' is not a number"),
    ("0", "port 0 is out of range 1..65535"),
    ("65536", "port 65536 is out of range 1..65535"),
    ("127.0.0.1:99999", "port 99999 is out of range 1..65535"),
    (":18944", "has no host before ':'"),
    ("localhost:", "port '' is not a number"),
    ("::1:18944", "IPv6 is not supported"),
    ("[::1]:18944", "IPv6 is not supported"),
    ("my host:18944", "the host has white space"),
])
def test_bad_addresses_say_what_is_wrong(text, says):
    with pytest.raises(IgtlError, match=None) as info:
        parse_igtl_address(text)
    assert says in str(info.value)
    assert "e.g. 18944 or 0.0.0.0:18944" in str(info.value) or "out of range" in says


def test_port_in_use_is_a_clear_error():
    with socket.create_server((HOST, 0)) as taken:
        port = taken.getsockname()[1]
        srv = IgtlServer(HOST, port)
        with pytest.raises(IgtlError) as info:
            srv.start()
        assert str(info.value) == (f"OpenIGTLink port {port} on 127.0.0.1 is in use (another "
                                   f"tdcr run or Slicer's server?)")
        srv.close()
    with IgtlServer(HOST, 0) as first:
        with pytest.raises(IgtlError, match="is in use"):
            IgtlServer(HOST, first.address[1]).start()


def test_constructor_checks():
    with pytest.raises(IgtlError, match="out of range"):
        IgtlServer(HOST, 70000)
    with pytest.raises(ValueError, match="publish_hz"):
        IgtlServer(HOST, 0, publish_hz=0)
    assert MAX_BODY_BYTES == 1 << 20


# -- what it sends -------------------------------------------------------------------------------

def test_publish_reaches_a_client_with_translations_and_timestamp(server, peers):
    client = peers.igtl(server.address[1])
    connected(server, 1)
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 deg about z
    server.publish(1234.25, np.array([1.5, -2.25, 180.0]), (10.0, 20.0, 30.0),
                   [3.0, 4.0, 150.0], rotation_tracker=rot)
    got = {}
    for name in ("TipToBase", "TipToTracker", "TargetToBase"):
        got[name] = client.wait_for_message(name, timeout=WAIT_S)
        assert got[name] is not None, name
        assert got[name].message_type == "TRANSFORM"
        assert got[name].timestamp == pytest.approx(1234.25, abs=1e-6)
    assert translation(got["TipToBase"]) == pytest.approx([1.5, -2.25, 180.0])
    assert translation(got["TipToTracker"]) == pytest.approx([10.0, 20.0, 30.0])
    assert translation(got["TargetToBase"]) == pytest.approx([3.0, 4.0, 150.0])
    assert np.asarray(got["TipToBase"].matrix)[:3, :3] == pytest.approx(np.eye(3))
    assert np.asarray(got["TipToTracker"].matrix)[:3, :3] == pytest.approx(rot)
    assert np.asarray(got["TargetToBase"].matrix)[:3, :3] == pytest.approx(np.eye(3))
    wait_until(lambda: server.stats.transforms_sent >= 3)


def test_a_nan_position_is_not_sent(server, peers):
    raw = peers.raw(server.address[1])
    connected(server, 1)
    server.publish(1.0, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0), (7.0, 8.0, 9.0))
    raw.wait_for(lambda p: len(p.messages) >= 3, "the first cycle")
    server.publish(2.0, (1.5, 2.0, 3.0), (math.nan, 5.0, 6.0), (7.0, 8.0, 9.0))  # tracker lost
    raw.wait_for(lambda p: any(m.timestamp == 2.0 for m in p.named("TargetToBase")), "cycle 2")
    server.publish(3.0, (1.5, 2.0, 3.0), (4.0, 5.0, 6.0), (7.0, 8.0, math.inf))
    raw.wait_for(lambda p: any(m.timestamp == 3.0 for m in p.named("TipToBase")), "cycle 3")
    stamps = {name: [m.timestamp for m in raw.named(name)]
              for name in ("TipToBase", "TipToTracker", "TargetToBase")}
    assert stamps["TipToBase"][-2:] == [2.0, 3.0]
    assert 2.0 not in stamps["TipToTracker"] and 3.0 in stamps["TipToTracker"]
    assert 2.0 in stamps["TargetToBase"] and 3.0 not in stamps["TargetToBase"]
    assert all(np.isfinite(np.asarray(m.matrix)).all() for m in raw.messages
               if m.message_type == "TRANSFORM")


def test_nothing_new_is_not_sent_again_but_a_new_client_gets_the_last(server, peers):
    raw = peers.raw(server.address[1])
    connected(server, 1)
    server.publish(5.0, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0), (7.0, 8.0, 9.0))
    raw.wait_for(lambda p: len(p.messages) >= 3)
    time.sleep(0.2)  # 40 cycles of the 200 Hz server
    raw.pump()
    assert len(raw.messages) == 3
    late = peers.raw(server.address[1])  # connects after the last publish
    late.wait_for(lambda p: len(p.messages) >= 3)
    assert [(m.device_name, m.timestamp) for m in late.messages] == [
        ("TipToBase", 5.0), ("TipToTracker", 5.0), ("TargetToBase", 5.0)]


def test_mode_and_status_on_connect_and_on_change(server, peers):
    server.set_status("ZEROING", "starting")
    early = peers.raw(server.address[1])
    early.wait_for(lambda p: p.named("Status"), "the first status")
    server.set_status("LEARNING", "loop 3: MVDPE 0.72 mm")
    early.wait_for(lambda p: len(p.named("Status")) == 2, "the changed status")
    late = peers.igtl(server.address[1])
    mode = late.wait_for_message("Mode", timeout=WAIT_S)
    status = late.wait_for_message("Status", timeout=WAIT_S)
    assert (mode.message_type, mode.string) == ("STRING", "LEARNING")
    assert status.string == "loop 3: MVDPE 0.72 mm"
    server.set_status("LEARNING", "loop 4: MVDPE 0.61 µm")  # the mode is unchanged
    status = late.wait_for_message("Status", timeout=WAIT_S)
    assert status.string == "loop 4: MVDPE 0.61 ?m"  # ASCII on the wire
    early.wait_for(lambda p: len(p.named("Status")) == 3)
    assert [m.string for m in early.named("Mode")] == ["ZEROING", "LEARNING"]
    assert late.wait_for_message("Mode", timeout=0.2) is None  # not sent again


# -- what it takes -------------------------------------------------------------------------------

def test_targets_as_transform_and_as_point(server, peers):
    assert server.latest_target() is None
    client = peers.igtl(server.address[1])
    send_target(client, target_transform(10.0, -5.5, 190.0))
    first = wait_until(server.latest_target, what="a target")
    assert first == (1, 10.0, -5.5, 190.0)
    assert server.latest_target() is first  # the same object until a new one arrives
    assert server.commander == f"127.0.0.1:{local_port(client)}"
    send_target(client, pyigtl.PointMessage(positions=[[1.25, 2.5, 170.0], [9.0, 9.0, 9.0]],
                                            device_name="Target"))
    wait_until(lambda: server.latest_target()[0] == 2, what="the second target")
    assert server.latest_target() == (2, 1.25, 2.5, 170.0)
    # OpenIGTLink 3 (Slicer): header version 2, with metadata
    msg = target_transform(-3.0, 4.0, 160.0)
    msg.header_version = 2
    msg.metadata = {"Sender": "test"}
    send_target(client, msg)
    wait_until(lambda: server.latest_target()[0] == 3, what="the version-2 target")
    assert server.latest_target() == (3, -3.0, 4.0, 160.0)
    assert server.stats.targets_received == 3


def test_other_messages_are_ignored(server, peers):
    client = peers.igtl(server.address[1])
    for msg in (pyigtl.StringMessage("hello", device_name="Target"),
                pyigtl.StringMessage("hello", device_name="Greeting"),
                target_transform(1.0, 2.0, 3.0, name="Needle")):
        assert client.send_message(msg, wait=True)
    send_target(client, target_transform(4.0, 5.0, 6.0))
    assert wait_until(server.latest_target) == (1, 4.0, 5.0, 6.0)
    s = server.stats
    assert (s.bad_messages, s.targets_rejected, s.clients_connected) == (0, 0, 1)


def test_only_the_commanders_stop_command_is_a_stop_request(server, peers, caplog):
    commander, other = peers.igtl(server.address[1]), peers.igtl(server.address[1])
    connected(server, 2)
    stop = pyigtl.StringMessage("stop", device_name="Command")
    assert other.send_message(stop, wait=True)  # before anyone commands: nobody's to stop
    send_target(commander, target_transform(1.0, 2.0, 3.0))
    wait_until(server.latest_target, what="a target")
    assert other.send_message(stop, wait=True)  # a listener's: ignored, said once
    assert commander.send_message(pyigtl.StringMessage("dance", device_name="Command"),
                                  wait=True)
    wait_until(lambda: "dance" in caplog.text, what="the unknown command logged")
    assert server.stop_request is None
    assert "only the commanding client may command" in caplog.text
    assert commander.send_message(pyigtl.StringMessage(" Stop\n", device_name="Command"),
                                  wait=True)
    why = wait_until(lambda: server.stop_request, what="the stop request")
    assert why == f"the commanding client 127.0.0.1:{local_port(commander)} sent Command stop"
    assert server.stats.clients_connected == 2  # nobody was dropped for it


def test_a_non_finite_target_is_rejected_and_logged_once(server, peers, caplog):
    caplog.set_level(logging.INFO, logger=LOGGER)
    client = peers.igtl(server.address[1])
    send_target(client, target_transform(math.nan, 0.0, 100.0))
    send_target(client, pyigtl.PointMessage(positions=[[0.0, math.inf, 100.0]],
                                            device_name="Target"))
    wait_until(lambda: server.stats.targets_rejected == 2, what="two rejections")
    assert server.latest_target() is None and server.commander is None
    send_target(client, target_transform(1.0, 2.0, 100.0))
    assert wait_until(server.latest_target) == (1, 1.0, 2.0, 100.0)
    rejected = [r for r in caplog.records if "target rejected" in r.getMessage()]
    assert len(rejected) == 1 and rejected[0].levelno == logging.WARNING
    assert f"127.0.0.1:{local_port(client)}" in rejected[0].getMessage()
    assert "non-finite" in rejected[0].getMessage()
    assert server.stats.clients_connected == 1


# -- the commander -------------------------------------------------------------------------------

def test_a_second_commander_is_refused_and_closed(server, peers, caplog):
    caplog.set_level(logging.INFO, logger=LOGGER)
    port = server.address[1]
    first = peers.igtl(port)
    send_target(first, target_transform(1.0, 1.0, 100.0))
    wait_until(server.latest_target)
    first_peer = f"127.0.0.1:{local_port(first)}"
    assert server.commander == first_peer
    second = peers.igtl(port)
    send_target(second, target_transform(50.0, 50.0, 50.0))
    refused = second.wait_for_message("Refused", timeout=WAIT_S)
    assert refused is not None and refused.message_type == "STRING"
    assert refused.string == (f"another client ({first_peer}) commands the robot; this "
                              f"connection is closed")
    wait_until(lambda: server.stats.clients_connected == 1, what="the refused one is closed")
    assert server.stats.refused_clients == 1
    assert server.latest_target() == (1, 1.0, 1.0, 100.0)  # its target was not taken
    send_target(first, target_transform(2.0, 2.0, 100.0))
    assert wait_until(lambda: server.latest_target()[0] == 2) and server.commander == first_peer
    warned = [r for r in caplog.records if "refused" in r.getMessage()]
    assert warned and warned[0].levelno == logging.WARNING
    assert f"127.0.0.1:{local_port(second)}" in warned[0].getMessage()


def test_refused_raw_client_reads_the_reason_then_end_of_stream(server, peers):
    port = server.address[1]
    first = peers.igtl(port)
    send_target(first, target_transform(1.0, 1.0, 100.0))
    wait_until(server.latest_target)
    raw = peers.raw(port)
    # a target and more behind it, in one write: the reason still arrives before the end
    raw.send(target_transform(9.0, 9.0, 9.0).pack() * 20)
    raw.wait_for(lambda p: p.eof, "end of stream")
    assert [m.device_name for m in raw.messages if m.message_type == "STRING"] == ["Refused"]
    wait_until(lambda: server.stats.clients_connected == 1)


def test_a_listener_is_not_refused_and_gets_the_transforms(server, peers):
    port = server.address[1]
    commander = peers.igtl(port)
    send_target(commander, target_transform(1.0, 2.0, 100.0))
    wait_until(server.latest_target)
    listener = peers.igtl(port)
    connected(server, 2)
    server.publish(7.0, (1.0, 2.0, 190.0), (4.0, 5.0, 6.0), (1.0, 2.0, 100.0))
    for c in (listener, commander):
        tip = c.wait_for_message("TipToBase", timeout=WAIT_S)
        assert tip is not None and translation(tip) == pytest.approx([1.0, 2.0, 190.0])
    assert listener.wait_for_message("Refused", timeout=0.2) is None
    s = server.stats
    assert (s.refused_clients, s.clients_connected, s.clients_total) == (0, 2, 2)


def test_the_next_client_commands_after_the_commander_leaves(server, peers, caplog):
    caplog.set_level(logging.INFO, logger=LOGGER)
    port = server.address[1]
    first, second = peers.igtl(port), peers.igtl(port)
    connected(server, 2)
    send_target(first, target_transform(1.0, 0.0, 100.0))
    wait_until(server.latest_target)
    first_peer = server.commander
    first.stop()
    wait_until(lambda: server.commander is None, what="the commander's disconnection")
    send_target(second, target_transform(0.0, 1.0, 100.0))
    wait_until(lambda: server.latest_target()[0] == 2, what="the new commander's target")
    assert server.latest_target() == (2, 0.0, 1.0, 100.0)
    second_peer = f"127.0.0.1:{local_port(second)}"
    assert server.commander == second_peer != first_peer
    assert server.stats.refused_clients == 0
    text = caplog.text
    assert f"the commander {first_peer} is gone" in text
    assert f"{second_peer} now commands the robot" in text


# -- robustness ----------------------------------------------------------------------------------

def _bad_crc() -> bytes:
    data = bytearray(target_transform(1.0, 2.0, 3.0).pack())
    data[-1] ^= 0xFF
    return bytes(data)


@pytest.mark.parametrize("data, problem", [
    (b"GET / HTTP/1.1\r\nHost: 127.0.0.1:18944\r\nUser-Agent: curl/8.0\r\nAccept: */*\r\n\r\n",
     "malformed header"),
    (_bad_crc(), "bad CRC in TRANSFORM 'Target'"),
    (pyigtl.PointMessage(positions=np.zeros((8, 3)), device_name="Target").pack(),
     "POINT body of 1088 bytes is over the cap of 1000 bytes"),
])
def test_bad_bytes_close_only_that_client(peers, caplog, data, problem):
    caplog.set_level(logging.INFO, logger=LOGGER)
    with IgtlServer(HOST, 0, publish_hz=200.0, max_body_bytes=1000) as server:
        port = server.address[1]
        good = peers.igtl(port)
        send_target(good, target_transform(1.0, 2.0, 100.0))
        wait_until(server.latest_target)
        bad = peers.raw(port)
        connected(server, 2)
        bad.send(data)
        bad.wait_for(lambda p: p.eof, "the bad client's end of stream")
        wait_until(lambda: server.stats.clients_connected == 1)
        assert server.stats.bad_messages == 1
        warned = [r for r in caplog.records if "bad message" in r.getMessage()]
        assert len(warned) == 1 and warned[0].levelno == logging.WARNING
        assert f"127.0.0.1:{bad.port}" in warned[0].getMessage()
        assert problem in warned[0].getMessage()
        # the others are still served
        server.publish(3.0, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0), (7.0, 8.0, 9.0))
        assert good.wait_for_message("TipToBase", timeout=WAIT_S) is not None
        send_target(good, target_transform(5.0, 6.0, 100.0))
        wait_until(lambda: server.latest_target()[0] == 2)


def test_a_client_that_does_not_read_is_dropped(peers, caplog):
    caplog.set_level(logging.INFO, logger=LOGGER)
    with IgtlServer(HOST, 0, publish_hz=1000.0, client_buffer_bytes=8192) as server:
        port = server.address[1]
        stuck = peers.raw(port, rcvbuf=4096)  # connects and never reads
        reader = peers.raw(port)
        connected(server, 2)
        stop = threading.Event()

        def cycle():
            k = 0
            while not stop.is_set():
                k += 1
                server.publish(k * 1e-3, (k, 0.0, 0.0), (0.0, k, 0.0), (0.0, 0.0, k))
                if k % 10 == 0:
                    server.set_status("RUN", f"cycle {k} " + "x" * 2000)
                time.sleep(0.0005)

        publisher = threading.Thread(target=cycle)
        publisher.start()
        try:
            def dropped():
                reader.pump()  # this one reads
                return server.stats.slow_clients == 1
            wait_until(dropped, what="the stuck client dropped")
            n = len(reader.messages)
            reader.wait_for(lambda p: len(p.messages) > n + 10, "the reader still served")
        finally:
            stop.set()
            publisher.join()
        assert server.stats.clients_connected == 1 and not reader.eof
        assert f"127.0.0.1:{stuck.port} is not reading" in caplog.text


def test_too_many_clients_are_refused(peers):
    with IgtlServer(HOST, 0, max_clients=1) as server:
        first = peers.raw(server.address[1])
        connected(server, 1)
        extra = peers.raw(server.address[1])
        extra.wait_for(lambda p: p.eof)
        assert [m.string for m in extra.named("Refused")] == [
            "too many clients (1 connected); this connection is closed"]
        assert server.stats.refused_clients == 1 and not first.eof


def test_close_is_idempotent_and_closes_every_socket(peers):
    server = IgtlServer(HOST, 0)
    server.close()  # never started: nothing to do
    server = IgtlServer(HOST, 0)
    server.start()
    port = server.address[1]
    raws = [peers.raw(port) for _ in range(3)]
    connected(server, 3)
    t0 = time.monotonic()
    server.close()
    assert time.monotonic() - t0 < 1.0 + WAIT_S  # bounded (it waits up to 1 s for the thread)
    assert not server.running
    for raw in raws:
        raw.wait_for(lambda p: p.eof, "the server's end of stream")
    with pytest.raises(ConnectionRefusedError), socket.create_connection((HOST, port), 1.0):
        pass
    server.close()
    with pytest.raises(IgtlError, match="started once"):
        server.start()


def test_publish_while_clients_come_and_go(peers):
    # 50 Hz: pyigtl's client stops only in a gap of more than 10 ms in what it receives
    with IgtlServer(HOST, 0, publish_hz=50.0) as server:
        port = server.address[1]
        errors: list[BaseException] = []
        stop = threading.Event()

        def cycle():
            k = 0
            try:
                while not stop.is_set():
                    k += 1
                    nan = math.nan if k % 7 == 0 else 0.0
                    server.publish(k * 1e-3, (k, 1.0, 2.0), (nan, 1.0, 2.0), (0.0, 0.0, 1.0),
                                   rotation_tracker=np.eye(3) if k % 2 else None)
                    time.sleep(0.0002)
            except BaseException as exc:
                errors.append(exc)

        publisher = threading.Thread(target=cycle)
        publisher.start()
        try:
            for k in range(12):
                raw = peers.raw(port)
                if k % 3 == 0:
                    raw.wait_for(lambda p: p.named("TipToBase"), "transforms")
                if k % 5 == 0:
                    raw.send(b"\x00" * 7)  # half a header, then gone
                raw.close()
                if k % 3 == 1:
                    client = peers.igtl(port)
                    assert client.wait_for_message("TipToBase", timeout=WAIT_S) is not None
                    client.stop()
        finally:
            stop.set()
            publisher.join()
        assert not errors and server.running
        last = peers.raw(port)
        server.publish(99.0, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0), (7.0, 8.0, 9.0))
        last.wait_for(lambda p: any(m.timestamp == 99.0 for m in p.named("TipToBase")),
                      "a final cycle")
        wait_until(lambda: server.stats.clients_connected == 1)


def test_publish_and_latest_target_allocate_nothing(server, peers):
    client = peers.igtl(server.address[1])
    send_target(client, target_transform(1.0, 2.0, 3.0))
    wait_until(server.latest_target)
    tip_b, tip_t, target = np.ones(3), np.full(3, 2.0), np.full(3, 3.0)
    rot = np.eye(3)
    calls = [0.0]

    def tick():
        calls[0] += 1e-3
        server.publish(calls[0], tip_b, tip_t, target, rot)
        server.latest_target()

    growth, peak = tick_alloc_bytes(tick)
    assert growth <= TICK_ALLOC_SLACK_BYTES and peak <= TICK_ALLOC_SLACK_BYTES, (growth, peak)

