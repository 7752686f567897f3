"""CAN transports: one way to open a python-can bus from the rig file or a URL.

Three kinds, picked by configuration:

* ``socketcan`` -- a real ``can0`` or a ``vcan0`` (when the kernel has SocketCAN);
* ``remote`` -- python-can-remote's websocket bus server, bound to 127.0.0.1, one bus shared by
  separate OS processes (the cross-process path used on machines without SocketCAN);
* ``virtual`` -- python-can's in-process bus (unit tests only).

URLs: ``socketcan://can0``, ``remote://127.0.0.1:54701`` (also ``ws://127.0.0.1:54701/``),
``virtual://name``. A remote host that is not a loopback address is refused unless the caller
passes ``allow_nonlocal=True``.

``python -m firmware_bridge.transport --port 0`` runs a bus server on 127.0.0.1 and prints
``LISTENING remote://127.0.0.1:PORT`` once it accepts connections. By default it is the
forwarding hub of :mod:`firmware_bridge.remote_hub` (same wire protocol, one thread hand-off
less per frame); ``--stock`` runs python-can-remote's own server.
"""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import logging
import os
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import can

from firmware_bridge.tcp import no_delay

__all__ = [
    "BadBusUrl",
    "NonLocalRemoteRefused",
    "RemoteServerHandle",
    "SocketCanUnavailable",
    "TransportError",
    "open_bus",
    "open_bus_from_rig",
    "open_bus_from_url",
    "parse_bus_url",
    "serve_remote_in_thread",
    "shutdown_bus",
    "start_remote_server",
    "vcan_available",
]

INTERFACES = ("socketcan", "remote", "virtual")
log = logging.getLogger(__name__)
_ROOT = Path(__file__).resolve().parents[1]


class TransportError(can.CanError):
    """A bus could not be opened as configured."""


class BadBusUrl(TransportError):
    """A bus URL or interface name is malformed or unknown."""


class NonLocalRemoteRefused(TransportError):
    """A remote bus server outside the loopback interface was asked for without permission."""


class SocketCanUnavailable(TransportError):
    """SocketCAN (or the named interface) does not exist on this machine."""


@dataclass(frozen=True)
class BusSpec:
    """A parsed bus address: interface, channel (python-can's meaning) and bit rate."""

    interface: str
    channel: str
    bitrate: int = 1_000_000


def _socketcan_kernel_support() -> str | None:
    """None when an AF_CAN raw socket can be created, else the reason it cannot."""
    family = getattr(socket, "AF_CAN", None)
    if family is None:
        return "this Python has no socket.AF_CAN (not Linux?)"
    try:
        sock = socket.socket(family, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"the kernel refuses AF_CAN sockets ({exc.strerror}); CONFIG_CAN is off"
    sock.close()
    return None


def vcan_available(name: str = "vcan0") -> bool:
    """True when SocketCAN works and the network interface ``name`` exists."""
    return _socketcan_kernel_support() is None and Path("/sys/class/net", name).exists()


def _check_loopback(host: str, allow_nonlocal: bool) -> None:
    if allow_nonlocal:
        return
    if host == "localhost":
        return
    try:
        if ipaddress.ip_address(host).is_loopback:
            return
    except ValueError:
        pass
    raise NonLocalRemoteRefused(
        f"remote bus host {host!r} is not a loopback address; only 127.0.0.1 is allowed "
        "(pass allow_nonlocal=True to override)"
    )


def _remote_ws_url(channel: str, allow_nonlocal: bool) -> str:
    """Normalise ``127.0.0.1:PORT`` / ``ws://...`` / ``remote://...`` to ``ws://host:port/``."""
    text = channel if "://" in channel else "ws://" + channel
    parts = urlsplit(text)
    if parts.scheme not in ("ws", "remote"):
        raise BadBusUrl(f"remote channel {channel!r}: scheme must be ws:// or remote://")
    if not parts.hostname or parts.port is None:
        raise BadBusUrl(f"remote channel {channel!r}: needs host:port")
    _check_loopback(parts.hostname, allow_nonlocal)
    return f"ws://{parts.hostname}:{parts.port}/"


def open_bus(interface: str, channel: str, bitrate: int = 1_000_000,
             allow_nonlocal: bool = False, **kw: Any) -> can.BusABC:
    """Open a python-can bus.

    ``interface`` is ``socketcan``, ``remote`` or ``virtual``; ``channel`` is the SocketCAN
    interface, the server address (``127.0.0.1:PORT`` or ``ws://127.0.0.1:PORT/``) or the
    virtual channel name. ``bitrate`` in bit/s (informative for socketcan and virtual: the
    kernel / nothing sets it). Extra keywords go to python-can.
    """
    if interface == "socketcan":
        reason = _socketcan_kernel_support()
        if reason is not None:
            raise SocketCanUnavailable(f"socketcan channel {channel!r} unavailable: {reason}")
        if not Path("/sys/class/net", channel).exists():
            raise SocketCanUnavailable(
                f"socketcan channel {channel!r} unavailable: no such network interface "
                "(for vcan: ip link add dev vcan0 type vcan && ip link set up vcan0)"
            )
        return can.Bus(interface="socketcan", channel=channel, **kw)
    if interface == "remote":
        url = _remote_ws_url(channel, allow_nonlocal)
        try:
            bus = can.Bus(interface="remote", channel=url, bitrate=bitrate, **kw)
        except OSError as exc:
            raise TransportError(f"remote bus server {url} unreachable: {exc}") from exc
        no_delay(bus.socket)  # http.client sets it when it connects; kept whatever it does
        return bus
    if interface == "virtual":
        return can.Bus(interface="virtual", channel=channel, bitrate=bitrate, **kw)
    raise BadBusUrl(f"bus interface {interface!r} unknown; use one of {', '.join(INTERFACES)}")


def shutdown_bus(bus: Any) -> None:
    """Shut a bus down whose transport may be gone already (the bus server killed, a socket
    reset): the OSError of closing a dead connection is not a new problem, and the bus is
    marked shut down so that python-can does not try again when it is collected. A wrapper
    with the real bus in ``wrapped`` (``LoggedBus``) is unwrapped."""
    inner = getattr(bus, "wrapped", bus)
    try:
        inner.shutdown()
    except OSError as exc:
        log.info("bus shutdown: its transport was gone already (%s)", exc)
        inner._is_shutdown = True  # python-can's own flag: its __del__ would shut down again


def parse_bus_url(url: str, bitrate: int = 1_000_000) -> BusSpec:
    """Split ``socketcan://can0`` | ``remote://127.0.0.1:PORT`` | ``ws://...`` | ``virtual://x``."""
    if "://" not in url:
        raise BadBusUrl(f"bus URL {url!r} has no scheme (socketcan://, remote://, virtual://)")
    scheme, rest = url.split("://", 1)
    rest = rest.rstrip("/")
    if scheme in ("remote", "ws"):
        return BusSpec("remote", rest, bitrate)
    if scheme in ("socketcan", "virtual"):
        if not rest:
            raise BadBusUrl(f"bus URL {url!r} names no channel")
        return BusSpec(scheme, rest, bitrate)
    raise BadBusUrl(f"bus URL {url!r}: scheme {scheme!r} unknown")


def open_bus_from_url(url: str, bitrate: int = 1_000_000, allow_nonlocal: bool = False,
                      **kw: Any) -> can.BusABC:
    """Open the bus a URL names (see :func:`parse_bus_url`)."""
    spec = parse_bus_url(url, bitrate)
    return open_bus(spec.interface, spec.channel, spec.bitrate, allow_nonlocal=allow_nonlocal,
                    **kw)


def open_bus_from_rig(bus_config: Any, **kw: Any) -> can.BusABC:
    """Open the bus of a rig file's ``[bus]`` section (a ``BusConfig``)."""
    return open_bus(bus_config.interface, bus_config.channel, bus_config.bitrate, **kw)


# ------------------------------------------------------------------------------ the bus server


class RemoteServerHandle:
    """A python-can-remote bus server in its own process; ``url`` is ``remote://127.0.0.1:P``."""

    def __init__(self, proc: subprocess.Popen[str], url: str) -> None:
        self.proc = proc
        self.url = url

    @property
    def port(self) -> int:
        return int(self.url.rsplit(":", 1)[1])

    def stop(self, timeout: float = 3.0) -> None:
        """Terminate the server process (then kill it if it does not go)."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout)
        if self.proc.stdout is not None:
            self.proc.stdout.close()

    def __enter__(self) -> RemoteServerHandle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def child_env() -> dict[str, str]:
    """Environment for a child process that imports this project (root on PYTHONPATH)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(_ROOT) + (os.pathsep + env["PYTHONPATH"]
                                      if env.get("PYTHONPATH") else "")
    return env


def start_remote_server(port: int = 0, channel: str = "tdcr", timeout: float = 10.0,
                        hub: bool = True) -> tuple[RemoteServerHandle, str]:
    """Start a bus server on 127.0.0.1 (``port`` 0: a free one) in its own process.

    ``hub`` False runs python-can-remote's stock server instead of the forwarding hub.
    Returns the handle (``stop()`` it, or use it as a context manager) and the bus URL.
    """
    cmd = [sys.executable, "-m", "firmware_bridge.transport", "--port", str(port),
           "--channel", channel] + ([] if hub else ["--stock"])
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            cwd=str(_ROOT), env=child_env())
    line = _read_line(proc, timeout)
    if not line.startswith("LISTENING "):
        proc.kill()
        proc.wait()
        raise TransportError(f"bus server did not start (said {line!r})")
    url = line.split(" ", 1)[1].strip()
    return RemoteServerHandle(proc, url), url


def _read_line(proc: subprocess.Popen[str], timeout: float) -> str:
    out: list[str] = []

    def reader() -> None:
        assert proc.stdout is not None
        out.append(proc.stdout.readline())

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    t.join(timeout)
    return out[0] if out else ""


def _make_server(port: int, channel: str, hub: bool = True) -> Any:
    """Bus server on 127.0.0.1. ``hub``: forward client to client directly (fewer thread
    hand-offs, see remote_hub); else python-can-remote's stock server."""
    from can_remote.server import RemoteServer

    from firmware_bridge.remote_hub import HubServer

    # Each client also gets a virtual bus on this channel (the stock server delivers through
    # it; the hub only for periodic tasks a client asks the server to run).
    cls = HubServer if hub else RemoteServer
    return cls("127.0.0.1", port, interface="virtual", channel=channel,
               receive_own_messages=False)


def serve_remote_in_thread(port: int = 0, channel: str = "tdcr", hub: bool = True
                           ) -> tuple[Any, str]:
    """Bus server in a daemon thread of this process (tests); ``shutdown()`` it when done."""
    server = _make_server(port, channel, hub)
    threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.1},
                     daemon=True).start()
    return server, f"remote://127.0.0.1:{server.server_port}"


def _main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser("python -m firmware_bridge.transport",
                                     description="CAN bus server on 127.0.0.1 (virtual bus)")
    parser.add_argument("--port", type=int, default=0, help="TCP port (0: a free one)")
    parser.add_argument("--channel", default="tdcr", help="virtual channel name behind it")
    parser.add_argument("--stock", action="store_true",
                        help="python-can-remote's stock server instead of the forwarding hub")
    args = parser.parse_args(argv)
    # Each client costs the server two threads; a short GIL switch interval keeps a frame from
    # waiting behind another thread's time slice (measured: fewer multi-ms stalls).
    sys.setswitchinterval(0.0005)
    server = _make_server(args.port, args.channel, hub=not args.stock)
    print(f"LISTENING remote://127.0.0.1:{server.server_port}", flush=True)
    with contextlib.suppress(KeyboardInterrupt):
        server.serve_forever(poll_interval=0.2)
    server.server_close()
    return 0


def wait_port(port: int, timeout: float = 5.0) -> None:
    """Block until 127.0.0.1:port accepts TCP connections (startup helper)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise TransportError(f"nothing listens on 127.0.0.1:{port}") from None
            time.sleep(0.02)


def _on_sigterm(*_: object) -> None:
    raise KeyboardInterrupt


if __name__ == "__main__":
    import signal

    signal.signal(signal.SIGTERM, _on_sigterm)
    raise SystemExit(_main())
