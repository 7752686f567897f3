"""Transports: URL parsing, virtual bus, the remote bus server across processes, SocketCAN."""

from __future__ import annotations

import can
import pytest

from firmware_bridge import transport as tr

VCAN_REASON = "no SocketCAN vcan0 on this machine (kernel CONFIG_CAN off or vcan0 not set up)"


def test_parse_bus_url_kinds():
    assert tr.parse_bus_url("socketcan://vcan0") == tr.BusSpec("socketcan", "vcan0")
    assert tr.parse_bus_url("remote://127.0.0.1:5000/") == tr.BusSpec("remote", "127.0.0.1:5000")
    assert tr.parse_bus_url("ws://127.0.0.1:5000/").interface == "remote"
    assert tr.parse_bus_url("virtual://x", 500_000) == tr.BusSpec("virtual", "x", 500_000)


@pytest.mark.parametrize("url", ["can0", "serial://x", "virtual://", "socketcan://"])
def test_bad_url_is_refused_with_its_text(url):
    with pytest.raises(tr.BadBusUrl, match="bus URL"):
        tr.parse_bus_url(url)


def test_unknown_interface_is_named():
    with pytest.raises(tr.BadBusUrl, match="'pcan' unknown"):
        tr.open_bus("pcan", "x")


def test_nonlocal_remote_is_refused():
    with pytest.raises(tr.NonLocalRemoteRefused, match=r"10\.0\.0\.5"):
        tr.open_bus_from_url("remote://10.0.0.5:5000")


def test_remote_without_port_is_refused():
    with pytest.raises(tr.BadBusUrl, match="host:port"):
        tr.open_bus("remote", "127.0.0.1")


def test_remote_unreachable_is_a_transport_error():
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(tr.TransportError, match="unreachable"):
        tr.open_bus_from_url(f"remote://127.0.0.1:{port}")


def test_virtual_bus_delivers_between_two_handles():
    a = tr.open_bus_from_url("virtual://tt1")
    b = tr.open_bus_from_url("virtual://tt1")
    try:
        a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        msg = b.recv(1.0)
        assert msg is not None and msg.arbitration_id == 0x123 and bytes(msg.data) == b"\x01\x02"
    finally:
        a.shutdown()
        b.shutdown()


def test_open_bus_from_rig_uses_bus_section(rig):
    bus_cfg = rig.bus.__class__(interface="virtual", channel="rigbus", bitrate=1_000_000)
    a = tr.open_bus_from_rig(bus_cfg)
    b = tr.open_bus("virtual", "rigbus")
    try:
        a.send(can.Message(arbitration_id=0x10, data=b"", is_extended_id=False))
        assert b.recv(1.0).arbitration_id == 0x10
    finally:
        a.shutdown()
        b.shutdown()


@pytest.mark.parametrize("hub", [True, False], ids=["hub", "stock"])
def test_remote_server_process_shares_one_bus_between_clients(hub):
    handle, url = tr.start_remote_server(hub=hub)
    try:
        assert url.startswith("remote://127.0.0.1:")
        a = tr.open_bus_from_url(url)
        b = tr.open_bus_from_url(url)
        try:
            a.send(can.Message(arbitration_id=0x181, data=b"\xaa" * 6, is_extended_id=False))
            msg = b.recv(2.0)
            assert msg is not None and msg.arbitration_id == 0x181
            assert bytes(msg.data) == b"\xaa" * 6
            assert a.recv(0.2) is None  # a client does not get its own frames back
        finally:
            a.shutdown()
            b.shutdown()
    finally:
        handle.stop()
    assert handle.proc.poll() is not None


def test_remote_hub_in_thread_fans_out_to_all_other_clients():
    server, url = tr.serve_remote_in_thread()
    try:
        a, b, c = (tr.open_bus_from_url(url) for _ in range(3))
        a.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
        assert b.recv(2.0).arbitration_id == 0x80
        assert c.recv(2.0).arbitration_id == 0x80
        assert a.recv(0.2) is None
        for bus in (a, b, c):
            bus.shutdown()
    finally:
        server.shutdown()
        server.server_close()


def test_an_in_process_hub_client_trades_frames_with_the_socket_clients(caplog):
    """HubBus: no socket of its own; a receiver gets frames in the sender's reader thread, a
    failing receiver is logged and the hub goes on; without a receiver recv() queues."""
    import socket
    import threading

    server, url = tr.serve_remote_in_thread()
    local = server.local_bus()
    try:
        a, b = tr.open_bus_from_url(url), tr.open_bus_from_url(url)
        assert a.socket.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY)
        a.send(can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False))
        got = local.recv(2.0)
        assert got.arbitration_id == 0x181 and bytes(got.data) == b"\x01"
        assert b.recv(2.0).arbitration_id == 0x181  # the socket clients still see each other
        seen: list[tuple[int, str]] = []

        def receiver(msg: can.Message) -> None:
            if msg.arbitration_id == 0x666:
                raise RuntimeError("bad frame")
            seen.append((msg.arbitration_id, threading.current_thread().name))
            local.send(can.Message(arbitration_id=0x281, data=b"\x02", is_extended_id=False))

        local.receiver = receiver
        a.send(can.Message(arbitration_id=0x666, data=b"", is_extended_id=False))
        a.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        reply = a.recv(2.0)
        assert reply is not None and reply.arbitration_id == 0x281  # not the failed frame
        assert seen == [(0x080, seen[0][1])] and seen[0][1] != threading.current_thread().name
        assert "0x666" in caplog.text
        assert local.recv(0.1) is None  # with a receiver nothing is queued
        for bus in (a, b):
            bus.shutdown()
    finally:
        local.shutdown()
        server.shutdown()
        server.server_close()
    assert local not in server.peers()


def test_remote_hub_runs_periodic_tasks_server_side():
    server, url = tr.serve_remote_in_thread()
    try:
        a, b = tr.open_bus_from_url(url), tr.open_bus_from_url(url)
        task = a.send_periodic(can.Message(arbitration_id=0x701, data=b"\x05",
                                           is_extended_id=False), 0.02)
        got = [b.recv(1.0) for _ in range(3)]
        assert all(m is not None and m.arbitration_id == 0x701 for m in got)
        task.stop()
        a.shutdown()
        b.shutdown()
    finally:
        server.shutdown()
        server.server_close()


@pytest.mark.skipif(tr.vcan_available(), reason="SocketCAN present: the refusal path is moot")
def test_socketcan_absent_gives_reason():
    with pytest.raises(tr.SocketCanUnavailable, match="unavailable"):
        tr.open_bus_from_url("socketcan://vcan0")


@pytest.mark.vcan
@pytest.mark.skipif(not tr.vcan_available(), reason=VCAN_REASON)
def test_vcan_delivers_between_two_sockets():
    a = tr.open_bus_from_url("socketcan://vcan0")
    b = tr.open_bus_from_url("socketcan://vcan0")
    try:
        a.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        assert b.recv(1.0).arbitration_id == 0x123
    finally:
        a.shutdown()
        b.shutdown()
