"""OpenIGTLink server: streams the tip to other programs (3D Slicer, SlicerIGT, PLUS, scripts)
and takes target tip positions from one of them.

Why our own transport: pyigtl's ``OpenIGTLinkServer`` is a single-threaded
``socketserver.TCPServer`` that serves ONE client at a time (a second one waits in the
backlog), installs its own SIGTERM/SIGINT handlers (which would break the controller's stop
path, and can only be installed from the main thread), polls with 10 ms socket timeouts and
prints tracebacks to stderr. So the protocol is pyigtl's (``firmware_bridge.igtl.messages`` packs
and unpacks every message with ``pyigtl.messages``; nothing is encoded here), and the transport
is this module: one daemon thread, one ``selectors`` loop over non-blocking sockets, any number
of clients (up to ``max_clients``), no signal handlers.

Threads:

* the cycle thread calls :meth:`IgtlServer.publish` (every tick is fine) and
  :meth:`IgtlServer.latest_target`. ``publish`` copies the numbers into preallocated buffers
  under a seqlock (one writer: call it from one thread only) and never blocks, locks, makes a
  system call or allocates a numpy object; ``latest_target`` returns the tuple the server
  thread built (lock-free, the same object until a new target arrives);
* the server thread (``igtl-server``) accepts, reads, parses and sends. It wakes when a socket
  is ready, and about ``publish_hz`` times a second to send what was published (when it
  changed), so the publisher never has to wake it;
* :meth:`IgtlServer.set_status` (any thread, rarely) takes a short lock.

Frames and units: B is the robot base frame, T the tracker's; positions in mm; timestamps are
the caller's clock in seconds (the run's clock, not Unix time).
"""

from __future__ import annotations

import contextlib
import errno
import ipaddress
import logging
import math
import selectors
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from firmware_bridge.igtl.messages import (
    COMMAND,
    MAX_BODY_BYTES,
    MODE,
    REFUSED,
    STATUS,
    STOP_COMMAND,
    TARGET,
    TARGET_TO_BASE,
    TIP_TO_BASE,
    TIP_TO_TRACKER,
    BadMessage,
    RejectedTarget,
    next_message,
    pack_string,
    pack_transform,
    string_text,
    target_position,
)

__all__ = [
    "CLIENT_BUFFER_BYTES",
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "MAX_CLIENTS",
    "IgtlError",
    "IgtlServer",
    "IgtlStats",
    "parse_igtl_address",
]

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
#: the OpenIGTLink port everyone uses (Slicer's, PLUS's default)
DEFAULT_PORT = 18944
#: a client whose unsent output grows past this many bytes is not reading: it is dropped
CLIENT_BUFFER_BYTES = 256 * 1024
#: connections beyond this many are refused
MAX_CLIENTS = 8
#: the kernel's send buffer per client is at most this (bytes; Linux doubles it): with our own
#: buffer it bounds how stale a slow client's poses get before it counts as not reading
KERNEL_SNDBUF_BYTES = 64 * 1024
#: a refused client gets this long (s) to read its Refused message before the socket closes
REFUSE_LINGER_S = 0.5
#: close() waits this long (s) for the server thread
CLOSE_TIMEOUT_S = 1.0
#: the server thread sleeps at most this long (s) between looks at its deadlines and status
IDLE_S = 0.05
#: after a failed accept() (no file descriptors left) the server thread waits this long (s)
ACCEPT_RETRY_S = 0.1
#: recv() size (bytes)
RECV_BYTES = 65536

# the publish buffer: t_s, tip in B (3), tip in T (3), target in B (3), R_T (9), R_B (9)
_T, _TIP_B, _TIP_T, _TARGET, _ROT_T, _ROT_B, _PUB_SIZE = 0, 1, 4, 7, 10, 19, 28


class IgtlError(Exception):
    """The OpenIGTLink server cannot do what was asked (bad address, port in use, ...)."""


def parse_igtl_address(text: str) -> tuple[str, int]:
    """``"PORT"`` -> (``"127.0.0.1"``, PORT); ``"HOST:PORT"`` -> (HOST, PORT). An explicit host
    is the only way to listen on anything but loopback. PORT is 1..65535; IPv4 addresses and
    host names only. Raises :class:`IgtlError` with a message for the user."""
    form = "give PORT (on 127.0.0.1) or HOST:PORT, e.g. 18944 or 0.0.0.0:18944"
    s = text.strip()
    if not s:
        raise IgtlError(f"empty OpenIGTLink address: {form}")
    if s.startswith("[") or s.count(":") > 1:
        raise IgtlError(f"OpenIGTLink address {text!r}: IPv6 is not supported; {form}")
    host, sep, port_text = s.rpartition(":")
    if sep:
        if not host:
            raise IgtlError(f"OpenIGTLink address {text!r} has no host before ':'; {form}")
        if any(ch.isspace() for ch in host):
            raise IgtlError(f"OpenIGTLink address {text!r}: the host has white space; {form}")
    else:
        host = DEFAULT_HOST
    if not (port_text.isascii() and port_text.isdigit()):
        raise IgtlError(f"OpenIGTLink address {text!r}: port {port_text!r} is not a number; "
                        f"{form}")
    port = int(port_text)
    if not 1 <= port <= 65535:
        raise IgtlError(f"OpenIGTLink address {text!r}: port {port} is out of range 1..65535")
    return host, port


@dataclass(frozen=True)
class IgtlStats:
    """Counters of an :class:`IgtlServer` since :meth:`IgtlServer.start`."""

    targets_received: int  #: valid targets accepted from the commander
    targets_rejected: int  #: Target messages with non-finite numbers or no points
    transforms_sent: int  #: TRANSFORM messages handed to clients (one per device and client)
    clients_connected: int  #: clients connected now (not counting ones being closed)
    clients_total: int  #: connections accepted
    refused_clients: int  #: connections refused (a second commander, too many clients)
    bad_messages: int  #: malformed headers, bad CRCs, oversize or unreadable bodies
    slow_clients: int  #: clients dropped for not reading


class _Client:
    """One connection, owned by the server thread."""

    __slots__ = ("closed", "closing_until", "events", "inbuf", "logged", "outbuf", "peer",
                 "shut_wr", "sock")

    def __init__(self, sock: socket.socket, peer: str) -> None:
        self.sock = sock
        self.peer = peer  # "HOST:PORT"
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.events = selectors.EVENT_READ
        self.closing_until: float | None = None  # set: refused, closes at this monotonic time
        self.shut_wr = False
        self.closed = False
        self.logged: set[str] = set()  # warnings already logged for this client


class IgtlServer:
    """OpenIGTLink server on ``host:port`` (port 0: an ephemeral one, see :attr:`address`).

    Sends TRANSFORM ``TipToBase`` (tip in B, mm), ``TipToTracker`` (tip in T, mm) and
    ``TargetToBase`` (the commanded target after the safety filter, in B, mm) to every client,
    at most ``publish_hz`` times a second and only when :meth:`publish` was called since; STRING
    ``Mode`` and ``Status`` when they change and to each new client. Takes targets (TRANSFORM
    or POINT ``Target``, mm in B) from one client, the commander (:attr:`commander`).

    ``max_body_bytes`` caps one incoming message's body; a client with more than
    ``client_buffer_bytes`` unsent is dropped as not reading; connections beyond
    ``max_clients`` are refused. :meth:`close` stops it (idempotent); a server is started once.
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *,
                 publish_hz: float = 60.0, max_body_bytes: int = MAX_BODY_BYTES,
                 client_buffer_bytes: int = CLIENT_BUFFER_BYTES,
                 max_clients: int = MAX_CLIENTS) -> None:
        if not isinstance(port, int) or not 0 <= port <= 65535:
            raise IgtlError(f"OpenIGTLink port {port!r} is out of range 0..65535")
        if not (math.isfinite(publish_hz) and publish_hz > 0):
            raise ValueError(f"publish_hz = {publish_hz!r}: must be > 0")
        for name, value in (("max_body_bytes", max_body_bytes),
                            ("client_buffer_bytes", client_buffer_bytes),
                            ("max_clients", max_clients)):
            if not value >= 1:
                raise ValueError(f"{name} = {value!r}: must be >= 1")
        self._host = host
        self._port = port
        self.publish_hz = float(publish_hz)
        self._period = 1.0 / self.publish_hz
        self._max_body = int(max_body_bytes)
        self._out_cap = int(client_buffer_bytes)
        self._max_clients = int(max_clients)

        # published by the cycle thread (seqlock, one writer): odd _wseq = a write in progress
        self._pub = np.zeros(_PUB_SIZE)
        self._tip_b = self._pub[_TIP_B:_TIP_T]
        self._tip_t = self._pub[_TIP_T:_TARGET]
        self._target = self._pub[_TARGET:_ROT_T]
        self._rot_t = self._pub[_ROT_T:_ROT_B].reshape(3, 3)
        self._rot_b = self._pub[_ROT_B:_PUB_SIZE].reshape(3, 3)
        assert self._rot_t.base is not None and self._rot_b.base is not None  # views
        self._has_rot_t = False
        self._has_rot_b = False
        self._wseq = 0

        # set_status (any thread): the newest request, under a short lock
        self._status_lock = threading.Lock()
        self._status_req: tuple[str, str] | None = None
        self._status_req_seq = 0

        # written by the server thread, read anywhere (single attribute reads and writes)
        self._latest_target: tuple[int, float, float, float] | None = None
        self._stop_request: str | None = None
        self._commander: _Client | None = None
        self._n_connected = 0
        self._targets_received = 0
        self._targets_rejected = 0
        self._transforms_sent = 0
        self._clients_total = 0
        self._refused = 0
        self._bad_messages = 0
        self._slow = 0

        # the server thread's own
        self._snap = np.empty(_PUB_SIZE)
        self._snap_rot_t = False
        self._snap_rot_b = False
        self._matrix = np.eye(4)
        self._eye3 = np.eye(3)
        self._sent_seq = 0
        self._next_pub = 0.0
        self._frame: list[bytes] | None = []  # the snapshot's transforms (None: not packed)
        self._status_seen_seq = 0
        self._mode_sent: str | None = None
        self._text_sent: str | None = None
        self._status_msgs = b""  # Mode + Status as last sent, for a client that connects
        self._clients: list[_Client] = []
        self._target_seq = 0
        self._accept_failing = False

        self._lifecycle = threading.Lock()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._stop = False
        self._listener: socket.socket | None = None
        self._sel: selectors.BaseSelector | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._address: tuple[str, int] = (host, port)

    # -- life cycle ------------------------------------------------------------------------

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) the server listens on (the bound port once started)."""
        return self._address

    @property
    def running(self) -> bool:
        """True while the server thread runs."""
        t = self._thread
        return t is not None and t.is_alive()

    def start(self) -> None:
        """Bind, listen and start the server thread. Raises :class:`IgtlError` when the port is
        in use or the address cannot be listened on."""
        with self._lifecycle:
            if self._closed or self._thread is not None:
                raise IgtlError("an IgtlServer is started once (make a new one)")
            host, port = self._host, self._port
            try:
                listener = socket.create_server((host, port), family=socket.AF_INET, backlog=8)
            except socket.gaierror as exc:
                raise IgtlError(f"cannot listen for OpenIGTLink on {host}:{port}: unknown host "
                                f"({exc.strerror})") from exc
            except OSError as exc:
                if exc.errno in (errno.EADDRINUSE, getattr(errno, "WSAEADDRINUSE", -1)):
                    raise IgtlError(f"OpenIGTLink port {port} on {host} is in use (another tdcr "
                                    f"run or Slicer's server?)") from exc
                raise IgtlError(f"cannot listen for OpenIGTLink on {host}:{port}: "
                                f"{exc.strerror or exc}") from exc
            try:
                listener.setblocking(False)
                bound_host, bound_port = listener.getsockname()[:2]
                wake_r, wake_w = socket.socketpair()
            except OSError as exc:
                listener.close()
                raise IgtlError(f"cannot set up the OpenIGTLink server: {exc}") from exc
            wake_r.setblocking(False)
            wake_w.setblocking(False)
            self._address = (bound_host, bound_port)
            self._listener, self._wake_r, self._wake_w = listener, wake_r, wake_w
            self._sel = selectors.DefaultSelector()
            self._sel.register(listener, selectors.EVENT_READ, "listener")
            self._sel.register(wake_r, selectors.EVENT_READ, "wake")
            self._thread = threading.Thread(target=self._run, name="igtl-server", daemon=True)
            self._thread.start()
        if ipaddress.ip_address(bound_host).is_loopback:
            log.info("OpenIGTLink server listening on %s:%d", bound_host, bound_port)
        else:
            log.warning("OpenIGTLink server listening on %s:%d: other machines can connect, and "
                        "the first to send a Target commands the robot", bound_host, bound_port)

    def close(self) -> None:
        """Stop the server thread and close every socket. Idempotent; returns within about
        ``CLOSE_TIMEOUT_S``."""
        with self._lifecycle:
            if self._closed:
                return
            self._closed = True
            thread = self._thread
        self._stop = True
        if thread is None:
            return
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")
        thread.join(CLOSE_TIMEOUT_S)
        if thread.is_alive():
            log.warning("the OpenIGTLink server thread did not stop within %.1f s",
                        CLOSE_TIMEOUT_S)
        else:
            self._wake_w.close()

    def __enter__(self) -> IgtlServer:
        if self._thread is None:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the cycle thread's side ------------------------------------------------------------

    def publish(self, t_s: float, tip_base_mm: npt.ArrayLike, tip_tracker_mm: npt.ArrayLike,
                target_base_mm: npt.ArrayLike, rotation_tracker: npt.ArrayLike | None = None,
                rotation_base: npt.ArrayLike | None = None) -> None:
        """Hand over this cycle's tip (in B and in T, mm, 3 numbers each), the target after
        the safety filter (in B, mm) and optionally the tip's rotation in T and in B (3x3;
        identity when None), at time ``t_s`` (s, the caller's clock: the messages' timestamp).
        A non-finite position (tracker lost) is not sent that cycle. Never blocks; one thread
        only (the cycle thread): the copy is guarded by a seqlock with one writer."""
        self._wseq += 1  # odd: the server thread does not take a copy now
        try:
            self._pub[_T] = t_s
            self._tip_b[...] = tip_base_mm
            self._tip_t[...] = tip_tracker_mm
            self._target[...] = target_base_mm
            if rotation_tracker is None:
                self._has_rot_t = False
            else:
                self._rot_t[...] = rotation_tracker
                self._has_rot_t = True
            if rotation_base is None:
                self._has_rot_b = False
            else:
                self._rot_b[...] = rotation_base
                self._has_rot_b = True
        finally:
            self._wseq += 1  # even: a consistent copy

    def latest_target(self) -> tuple[int, float, float, float] | None:
        """(sequence, x, y, z) of the newest valid target received (mm, frame B), or None
        before the first. The sequence counts accepted targets from 1; the same tuple object
        comes back until a new target arrives (lock-free, allocates nothing)."""
        return self._latest_target

    def set_status(self, mode: str, text: str) -> None:
        """The run's mode (``"LEARNING"``, ...) and a one-line status (``"loop 3: MVDPE 0.72
        mm"``): sent as STRING ``Mode`` and ``Status`` when they change (ASCII; at most 4096
        characters), and to each client that connects. Any thread; cheap."""
        with self._status_lock:
            self._status_req = (str(mode), str(text))
            self._status_req_seq += 1

    @property
    def commander(self) -> str | None:
        """``"HOST:PORT"`` of the client whose targets are taken, or None."""
        c = self._commander
        return None if c is None else c.peer

    @property
    def stats(self) -> IgtlStats:
        """The counters now (a snapshot)."""
        return IgtlStats(
            targets_received=self._targets_received, targets_rejected=self._targets_rejected,
            transforms_sent=self._transforms_sent, clients_connected=self._n_connected,
            clients_total=self._clients_total, refused_clients=self._refused,
            bad_messages=self._bad_messages, slow_clients=self._slow)

    # -- the server thread --------------------------------------------------------------------

    def _run(self) -> None:
        sel = self._sel
        assert sel is not None
        try:
            while not self._stop:
                now = time.monotonic()
                self._status_step()
                timeout = self._publish_step(now)
                self._expire_refused(now)
                for key, mask in sel.select(timeout):
                    if self._stop:
                        break
                    if key.data == "listener":
                        self._accept()
                    elif key.data == "wake":
                        with contextlib.suppress(OSError):
                            self._wake_r.recv(64)
                    else:
                        self._serve(key.data, mask)
        except Exception:
            log.exception("the OpenIGTLink server thread failed: the server is down")
        finally:
            for c in list(self._clients):
                self._drop(c, None)
            for s in (self._listener, self._wake_r):
                with contextlib.suppress(OSError):
                    s.close()
            sel.close()
            self._commander = None

    def _serve(self, c: _Client, mask: int) -> None:
        """One ready client; a bug in handling it drops the client, not the server."""
        try:
            if mask & selectors.EVENT_WRITE and not c.closed:
                self._flush(c)
            if mask & selectors.EVENT_READ and not c.closed:
                self._read(c)
        except Exception:
            log.exception("OpenIGTLink client %s: unexpected error; closing it", c.peer)
            self._drop(c, None)

    def _accept(self) -> None:
        for _ in range(16):
            try:
                sock, addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # out of file descriptors, ...
                if not self._accept_failing:
                    log.warning("OpenIGTLink server: accept failed (%s); retrying every %.1f s",
                                exc, ACCEPT_RETRY_S)
                self._accept_failing = True
                time.sleep(ACCEPT_RETRY_S)  # the listener stays ready: do not spin on it
                return
            self._accept_failing = False
            peer = f"{addr[0]}:{addr[1]}"
            try:
                sock.setblocking(False)
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF,
                                min(self._out_cap, KERNEL_SNDBUF_BYTES))
            except OSError as exc:
                log.warning("OpenIGTLink client %s: cannot set up its socket (%s)", peer, exc)
                sock.close()
                continue
            c = _Client(sock, peer)
            self._clients.append(c)
            self._clients_total += 1
            self._sel.register(sock, selectors.EVENT_READ, c)
            if self._n_connected >= self._max_clients:
                self._refuse(c, f"too many clients ({self._max_clients} connected); this "
                                f"connection is closed")
                continue
            self._count()
            log.info("OpenIGTLink client %s connected (%d connected)", peer, self._n_connected)
            hello = self._status_msgs + b"".join(self._frame_messages())
            if hello:
                self._queue(c, hello)

    def _read(self, c: _Client) -> None:
        try:
            data = c.sock.recv(RECV_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._drop(c, f"connection lost ({exc.strerror or exc})")
            return
        if not data:
            self._drop(c, "disconnected")
            return
        if c.closing_until is not None:
            return  # refused: what it sends is discarded
        c.inbuf += data
        while not c.closed and c.closing_until is None:
            try:
                got = next_message(c.inbuf, self._max_body)
                if got is None:
                    return
                self._handle(c, *got)
            except BadMessage as exc:
                self._bad_messages += 1
                log.warning("OpenIGTLink client %s sent a bad message: %s; closing it",
                            c.peer, exc)
                self._drop(c, None)
                return

    def _handle(self, c: _Client, fields: dict, body: bytes) -> None:
        """One complete message from ``c``: Targets, and the commander's STRING ``Command``
        (Slicer also sends STATUS, capability and other messages: ignored)."""
        if fields["device_name"] == COMMAND and fields["message_type"] == "STRING":
            self._command(c, string_text(fields, body))
            return
        if fields["device_name"] != TARGET:
            return
        mtype = fields["message_type"]
        if mtype not in ("TRANSFORM", "POINT"):
            self._warn_once(c, f"type {mtype}", "ignoring a %s %r (a target is a TRANSFORM or "
                            "a POINT)", mtype, TARGET)
            return
        cmd = self._commander
        if cmd is not None and cmd is not c:
            self._refuse(c, f"another client ({cmd.peer}) commands the robot; this connection "
                            f"is closed")
            return
        try:
            x, y, z = target_position(fields, body)
        except RejectedTarget as exc:
            self._targets_rejected += 1
            self._warn_once(c, "rejected", "target rejected: %s (further ones from this client "
                            "are counted, not logged)", exc)
            return
        if cmd is None:
            self._commander = c
            log.info("OpenIGTLink client %s now commands the robot", c.peer)
        self._target_seq += 1
        self._targets_received += 1
        self._latest_target = (self._target_seq, x, y, z)

    def _command(self, c: _Client, text: str) -> None:
        """``Command`` "stop" from the commander: :attr:`stop_request` says so; from anyone
        else, or another word, it is logged and ignored."""
        word = text.strip().lower()
        if self._commander is not c:
            self._warn_once(c, "command", "ignoring Command %r: only the commanding client "
                            "may command", text)
        elif word != STOP_COMMAND:
            self._warn_once(c, f"command {word}", "ignoring Command %r (known: %r)", text,
                            STOP_COMMAND)
        elif self._stop_request is None:
            self._stop_request = f"the commanding client {c.peer} sent Command stop"
            log.info("OpenIGTLink: %s", self._stop_request)

    @property
    def stop_request(self) -> str | None:
        """Why the commanding client asked the run to stop (its ``Command`` "stop"), or
        None. Lock-free: one attribute written once by the server thread."""
        return self._stop_request

    def _warn_once(self, c: _Client, key: str, fmt: str, *args: object) -> None:
        if key not in c.logged:
            c.logged.add(key)
            log.warning("OpenIGTLink client %s: " + fmt, c.peer, *args)

    def _refuse(self, c: _Client, reason: str) -> None:
        """Send ``c`` a Refused STRING, then close it (after it has had REFUSE_LINGER_S to
        read it)."""
        self._refused += 1
        log.warning("OpenIGTLink client %s refused: %s", c.peer, reason)
        c.closing_until = time.monotonic() + REFUSE_LINGER_S
        c.inbuf.clear()
        self._count()
        self._queue(c, pack_string(REFUSED, reason, float(self._pub[_T])))

    def _expire_refused(self, now: float) -> None:
        for c in [c for c in self._clients if c.closing_until is not None]:
            if now >= c.closing_until:
                self._drop(c, None)

    def _queue(self, c: _Client, data: bytes) -> None:
        if c.closed:
            return
        c.outbuf += data
        self._flush(c)

    def _flush(self, c: _Client) -> None:
        try:
            while c.outbuf:
                n = c.sock.send(c.outbuf)
                del c.outbuf[:n]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError as exc:
            self._drop(c, f"connection lost ({exc.strerror or exc})")
            return
        if len(c.outbuf) > self._out_cap:
            self._slow += 1
            log.warning("OpenIGTLink client %s is not reading (%d bytes unsent, the cap is %d); "
                        "dropping it", c.peer, len(c.outbuf), self._out_cap)
            self._drop(c, None)
            return
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if c.outbuf else 0)
        if events != c.events:
            self._sel.modify(c.sock, events, c)
            c.events = events
        if not c.outbuf and c.closing_until is not None and not c.shut_wr:
            c.shut_wr = True  # all said: FIN, and the peer reads to the end before EOF
            with contextlib.suppress(OSError):
                c.sock.shutdown(socket.SHUT_WR)

    def _drop(self, c: _Client, why: str | None) -> None:
        """Close ``c``; ``why`` (when given) is logged at info level."""
        if c.closed:
            return
        c.closed = True
        with contextlib.suppress(Exception):
            self._sel.unregister(c.sock)
        with contextlib.suppress(OSError):
            c.sock.close()
        with contextlib.suppress(ValueError):
            self._clients.remove(c)
        self._count()
        if why is not None:
            log.info("OpenIGTLink client %s %s (%d connected)", c.peer, why, self._n_connected)
        if c is self._commander:
            self._commander = None
            if not self._stop:
                log.info("OpenIGTLink: the commander %s is gone; the next client to send a "
                         "Target commands the robot", c.peer)

    def _count(self) -> None:
        self._n_connected = sum(1 for c in self._clients if c.closing_until is None)

    def _broadcast(self, data: bytes) -> int:
        """Queue ``data`` to every client not being closed; how many got it."""
        n = 0
        for c in list(self._clients):
            if c.closing_until is None and not c.closed:
                self._queue(c, data)
                n += 1
        return n

    def _status_step(self) -> None:
        if self._status_req_seq == self._status_seen_seq:
            return
        with self._status_lock:
            req, self._status_seen_seq = self._status_req, self._status_req_seq
        assert req is not None
        mode, text = req
        t = float(self._pub[_T])
        out = b""
        if mode != self._mode_sent:
            out += pack_string(MODE, mode, t)
            self._mode_sent = mode
        if text != self._text_sent:
            out += pack_string(STATUS, text, t)
            self._text_sent = text
        if out:
            self._status_msgs = (pack_string(MODE, self._mode_sent, t)
                                 + pack_string(STATUS, self._text_sent, t))
            self._broadcast(out)

    def _publish_step(self, now: float) -> float:
        """Send what was published, when it changed and the rate allows; the select timeout
        until the next look (s)."""
        if now < self._next_pub:
            return min(self._next_pub - now, IDLE_S)
        if self._wseq == self._sent_seq or not self._take_snapshot():
            # nothing new: look again soon (the publisher never wakes this thread)
            return min(self._period / 4, IDLE_S)
        self._next_pub = now + self._period
        self._frame = None  # a new snapshot: packed when a client needs it
        if self._n_connected:
            msgs = self._frame_messages()
            if msgs:
                self._transforms_sent += len(msgs) * self._broadcast(b"".join(msgs))
        return min(self._period, IDLE_S)

    def _frame_messages(self) -> list[bytes]:
        """The last snapshot's TRANSFORM messages (packed once; none before a snapshot)."""
        if self._frame is None:
            self._frame = []
            if self._sent_seq:
                snap = self._snap
                t = float(snap[_T])
                for name, xyz, rot9 in (
                        (TIP_TO_BASE, snap[_TIP_B:_TIP_T],
                         snap[_ROT_B:] if self._snap_rot_b else None),
                        (TIP_TO_TRACKER, snap[_TIP_T:_TARGET],
                         snap[_ROT_T:_ROT_B] if self._snap_rot_t else None),
                        (TARGET_TO_BASE, snap[_TARGET:_ROT_T], None)):
                    msg = self._pack(name, xyz, rot9, t)
                    if msg is not None:
                        self._frame.append(msg)
        return self._frame

    def _take_snapshot(self) -> bool:
        """Copy the published buffer (seqlock read); False when the writer kept writing."""
        for _ in range(100):
            seq = self._wseq
            if seq & 1:
                time.sleep(0)  # the writer is mid-copy: let it finish
                continue
            self._snap[...] = self._pub
            self._snap_rot_t, self._snap_rot_b = self._has_rot_t, self._has_rot_b
            if self._wseq == seq:
                self._sent_seq = seq
                return True
        return False

    def _pack(self, name: str, xyz: np.ndarray, rot9: np.ndarray | None, t: float) -> bytes | None:
        """TRANSFORM ``name`` with translation ``xyz`` (mm) and rotation ``rot9`` (row-major 3x3,
        identity when None), or None when a number is not finite."""
        m = self._matrix
        m[:3, 3] = xyz
        m[:3, :3] = self._eye3 if rot9 is None else rot9.reshape(3, 3)
        if not np.isfinite(m).all():
            return None
        return pack_transform(name, m, t)
