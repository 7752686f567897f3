"""A python-can-remote bus server that forwards frames between clients directly.

python-can-remote's stock server gives each websocket client a virtual bus and a sender thread:
a frame from client A goes through A's reader thread, a deep copy into B's queue, B's sender
thread, then B's socket (two thread hand-offs per frame). Here A's reader thread writes the
frame to every other client's socket itself (each socket has its own send lock), which removes
one hand-off and the copy. Clients are unchanged (``can.Bus(interface="remote")``); periodic
tasks requested by a client still run on the per-client virtual bus, as in the stock server.

A program that serves the hub can also be one of its clients without a socket:
:meth:`HubServer.local_bus` gives a :class:`HubBus` whose frames go straight to the websocket
clients, and whose received frames are handed to a ``receiver`` callable in the sending
client's reader thread (or queued for ``recv()``). The emulated rig (``tdcr sim``) uses it:
a lockstep cycle then crosses one socket each way instead of two, with one thread hand-off
fewer per frame.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import can
from can_remote.server import ClientRequestHandler, RemoteServer, RemoteServerProtocol
from can_remote.websocket import WebSocket, WebsocketClosed, get_accept_key

from firmware_bridge.tcp import no_delay

__all__ = ["HubBus", "HubServer"]

log = logging.getLogger(__name__)


class _HubProtocol(RemoteServerProtocol):
    """One client: frames it sends are written straight to the other clients' sockets."""

    def __init__(self, config: dict[str, Any], websocket: WebSocket, hub: HubServer) -> None:
        self._hub = hub
        super().__init__(config, websocket)

    def send_bus_response(self, channel_info: str) -> None:
        # Join the hub before the client learns it is connected: no frame sent after its
        # open_bus() returns can miss it.
        self._hub.add(self)
        super().send_bus_response(channel_info)

    def _receive_from_client(self) -> None:
        while self.running:
            try:
                event = self.recv()
            except WebsocketClosed as exc:
                log.info("websocket closed: %s", exc)
                break
            if event is None:
                continue
            if isinstance(event, can.Message):
                event.timestamp = time.time()
                _forward(self._hub, self, event)
            elif event.get("type") == "periodic_start":
                msg = can.Message(**event["payload"]["msg"])
                task = self._send_tasks.get(msg.arbitration_id)
                if task is not None:
                    task.modify_data(msg)
                else:
                    self._send_tasks[msg.arbitration_id] = self.bus.send_periodic(
                        msg, event["payload"]["period"], event["payload"].get("duration"))
            elif event.get("type") == "periodic_stop":
                task = self._send_tasks.pop(event["payload"], None)
                if task is not None:
                    task.stop()


class _HubHandler(ClientRequestHandler):
    """HTTP handler: upgrades to a websocket and runs a :class:`_HubProtocol`."""

    def start_websocket(self) -> None:
        offered = [p.strip() for p in
                   self.headers.get("Sec-WebSocket-Protocol", "can.json.v1").split(",")]
        chosen = "can.binary+json.v1" if "can.binary+json.v1" in offered else "can.json.v1"
        self.send_response(101)
        self.send_header("Upgrade", "WebSocket")
        self.send_header("Connection", "Upgrade")
        self.send_header("Sec-WebSocket-Accept", get_accept_key(self.headers["Sec-WebSocket-Key"]))
        self.send_header("Sec-WebSocket-Protocol", chosen)
        self.end_headers()
        no_delay(self.request)
        hub: HubServer = self.server  # type: ignore[assignment]
        protocol = _HubProtocol(hub.config, WebSocket(None, chosen, sock=self.request), hub)
        protocol.sock = self.request
        try:
            protocol.run()
        finally:
            hub.remove(protocol)


class HubServer(RemoteServer):
    """python-can-remote server (same wire protocol) with direct client-to-client forwarding."""

    def __init__(self, host: str, port: int, **config: Any) -> None:
        super().__init__(host, port, **config)
        self.RequestHandlerClass = _HubHandler
        self._lock = threading.Lock()
        self._peers: tuple[Any, ...] = ()

    def add(self, protocol: Any) -> None:
        """Join a client (a websocket protocol or a :class:`HubBus`: anything with ``send_msg``)."""
        with self._lock:
            self._peers = (*self._peers, protocol)

    def remove(self, protocol: Any) -> None:
        with self._lock:
            self._peers = tuple(p for p in self._peers if p is not protocol)

    def peers(self) -> tuple[Any, ...]:
        """The connected clients (a snapshot; safe to iterate while others connect)."""
        return self._peers

    def drop_clients(self) -> int:
        """Disconnect every websocket client at once (their sockets shut down, as when the
        server's process dies); returns how many. In-process clients stay."""
        n = 0
        for peer in self.peers():
            sock = getattr(peer, "sock", None)
            if sock is not None:
                with contextlib.suppress(OSError):
                    sock.shutdown(socket.SHUT_RDWR)
                n += 1
        return n

    def local_bus(self) -> HubBus:
        """A client of this hub inside this process (see :class:`HubBus`)."""
        return HubBus(self)


def _forward(hub: HubServer, sender: object, msg: can.Message) -> None:
    for peer in hub.peers():
        if peer is not sender:
            try:
                peer.send_msg(msg)
            except OSError as exc:  # that client went away; its thread cleans up
                log.debug("drop frame to closed client: %s", exc)


class HubBus(can.BusABC):
    """A python-can bus that is a client of a :class:`HubServer` in the same process.

    ``send()`` writes the frame to every other client of the hub. A frame from another client
    goes to ``receiver(msg)`` when one is set, called in that client's reader thread (it must
    not block, and must not keep or change the message), else to a queue that ``recv()``
    reads. An exception in the receiver is logged; the hub goes on.
    """

    def __init__(self, hub: HubServer, receiver: Callable[[can.Message], object] | None = None
                 ) -> None:
        self._hub = hub
        self._queue: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        self.receiver = receiver
        self.channel_info = "python-can-remote hub, in-process client"
        super().__init__(channel="hub-local")
        hub.add(self)

    def send_msg(self, msg: can.Message) -> None:
        """Called by the hub with a frame from another client."""
        receiver = self.receiver
        if receiver is None:
            self._queue.put(msg)
            return
        try:
            receiver(msg)
        except Exception:  # one bad frame must not stop the sender's reader thread
            log.exception("in-process hub client failed on frame 0x%03X", msg.arbitration_id)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        msg.timestamp = time.time()
        _forward(self._hub, self, msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            return self._queue.get(timeout=timeout), False
        except queue.Empty:
            return None, False

    def shutdown(self) -> None:
        self._hub.remove(self)
        super().shutdown()
