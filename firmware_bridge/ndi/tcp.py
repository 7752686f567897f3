"""The NDI Vega's Combined API over Ethernet: tracker ports ``tcp://HOST[:PORT]`` and the TCP line.

A Polaris Vega serves the same Combined API as a serial Polaris on TCP port 8765 (what NDI's
ndicapi ``ndiOpenNetwork`` and scikit-surgerynditracker's ``vega`` tracker type connect to).
Commands and replies are the same bytes; what a serial line has and Ethernet has not is a line
speed and a break, so over TCP the client sends no COMM and no break (INIT still applies).

:class:`TcpLine` is the socket with the calls of a pyserial port that
:class:`firmware_bridge.ndi.client.NdiClient` makes (``fileno``, ``write``, the buffer resets,
``close``); the client reads and writes its non-blocking descriptor directly, as it does a
serial port's. pyserial's own ``socket://`` handler is not used: its ``close()`` sleeps 0.3 s
(the loop closes a lost line on its cycle thread), it cannot set a connect timeout (a fixed
5 s) and it leaves Nagle's algorithm on.

A pulled cable sends nothing: no FIN, no RST. So the line sets ``TCP_USER_TIMEOUT`` (Linux) to
:data:`LOST_AFTER_S`: once a request has gone unacknowledged that long the kernel drops the
connection and the next read or write fails, the same ``OSError`` a pulled USB cable gives,
which the loop's tracker link answers by re-opening the line. TCP keepalive does the same for
an idle line (bring-up).
"""

from __future__ import annotations

import contextlib
import select
import socket
import time
import urllib.parse

__all__ = [
    "DEFAULT_TCP_PORT",
    "LOST_AFTER_S",
    "TCP_SCHEME",
    "TcpLine",
    "format_tcp_port",
    "is_tcp_port",
    "parse_tcp_port",
]

TCP_SCHEME = "tcp://"
#: the Vega's Combined API port (NDI)
DEFAULT_TCP_PORT = 8765
#: unacknowledged data (or an idle line's keepalive probes) this long: the connection is lost
LOST_AFTER_S = 2.0

_FORM = "expected tcp://HOST or tcp://HOST:PORT (the Vega's address; port 8765 by default)"


def is_tcp_port(port: str) -> bool:
    """True for a tracker port naming a TCP address (``tcp://...``), False for a device path."""
    return port[:len(TCP_SCHEME)].lower() == TCP_SCHEME


def parse_tcp_port(port: str) -> tuple[str, int]:
    """``tcp://HOST[:PORT]`` -> (host, port); ValueError saying what is wrong (the caller names
    the port)."""
    if not is_tcp_port(port):
        raise ValueError(f"not a TCP address; {_FORM}")
    try:
        parts = urllib.parse.urlsplit(port)
        number = parts.port
    except ValueError as exc:  # a port that is no number, or outside 0..65535
        raise ValueError(f"bad port ({exc}); {_FORM}") from None
    if parts.path not in ("", "/") or parts.query or parts.fragment or parts.username:
        raise ValueError(f"only a host and a port may follow tcp://; {_FORM}")
    if not parts.hostname:
        raise ValueError(f"no host; {_FORM}")
    if number is None:
        if port.rstrip("/").endswith(":"):
            raise ValueError(f"empty port; {_FORM}")
        number = DEFAULT_TCP_PORT
    if not 1 <= number <= 65535:
        raise ValueError(f"port {number} is not in 1..65535; {_FORM}")
    return parts.hostname, number


def format_tcp_port(host: str, port: int) -> str:
    """The ``tcp://HOST:PORT`` form (an IPv6 address in brackets)."""
    return f"{TCP_SCHEME}[{host}]:{port}" if ":" in host else f"{TCP_SCHEME}{host}:{port}"


class TcpLine:
    """A connected, non-blocking TCP socket to a tracker, shaped like the pyserial port the
    client uses. Raises ``OSError`` subclasses whose message names the address and the likely
    cause: ``ConnectionRefusedError`` (nothing listens there), ``TimeoutError`` (nothing
    answers), ``OSError`` (no such host, no route)."""

    def __init__(self, port: str, connect_timeout_s: float = 2.0,
                 write_timeout_s: float = 1.0) -> None:
        try:
            host, number = parse_tcp_port(port)
        except ValueError as exc:
            raise ValueError(f"tracker port {port!r}: {exc}") from None
        self.url = format_tcp_port(host, number)
        self.write_timeout_s = write_timeout_s
        where = f"tracker at {self.url}"
        try:
            sock = socket.create_connection((host, number), timeout=connect_timeout_s)
        except ConnectionRefusedError:
            raise ConnectionRefusedError(f"{where}: connection refused (is the Vega on and at "
                                         "that address?)") from None
        except TimeoutError:
            raise TimeoutError(f"{where}: no answer to the connection within "
                               f"{connect_timeout_s:g} s (is the Vega on, cabled to this "
                               "network and at that address?)") from None
        except socket.gaierror as exc:
            raise OSError(f"{where}: cannot resolve the host {host!r} ({exc.strerror})") from None
        except OSError as exc:
            raise OSError(f"{where}: cannot connect ({exc.strerror or exc})") from None
        _tune(sock)
        sock.setblocking(False)
        self._sock: socket.socket | None = sock

    @property
    def is_open(self) -> bool:
        return self._sock is not None

    def _socket(self) -> socket.socket:
        if self._sock is None:
            raise OSError(f"tracker at {self.url}: the connection is closed")
        return self._sock

    def fileno(self) -> int:
        return self._socket().fileno()

    def write(self, data: bytes) -> int:
        """Send all of ``data``, waiting up to the write timeout; OSError if the line is gone
        or the tracker takes nothing for that long."""
        sock = self._socket()
        view = memoryview(data)
        deadline = time.monotonic() + self.write_timeout_s
        while view:
            try:
                view = view[sock.send(view):]
                continue
            except BlockingIOError:
                pass
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not select.select([], [sock], [], remaining)[1]:
                raise TimeoutError(f"tracker at {self.url}: write timed out after "
                                   f"{self.write_timeout_s:g} s")
        return len(data)

    def reset_input_buffer(self) -> None:
        """Drop what has arrived (as a serial port's input flush). OSError when the tracker
        closed the connection."""
        sock = self._socket()
        while True:
            try:
                data = sock.recv(65536)
            except BlockingIOError:
                return
            if not data:
                raise ConnectionResetError(f"tracker at {self.url}: the tracker closed the "
                                           "connection")

    def reset_output_buffer(self) -> None:
        """Nothing to do: what TCP has taken is on its way."""

    def close(self) -> None:
        """Close the connection (never blocks)."""
        sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.close()


def _tune(sock: socket.socket) -> None:
    """No Nagle delay on the small requests; a dead peer noticed after :data:`LOST_AFTER_S`."""
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
    idle = max(1, int(LOST_AFTER_S / 2))
    for name, value in (("TCP_KEEPIDLE", idle), ("TCP_KEEPINTVL", 1), ("TCP_KEEPCNT", 2),
                        ("TCP_USER_TIMEOUT", int(LOST_AFTER_S * 1000))):
        opt = getattr(socket, name, None)
        if opt is not None:  # Linux has all of them
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, opt, value)
