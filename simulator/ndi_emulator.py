"""Emulated NDI Polaris tracker on a pseudo-terminal (and, as a Vega, over TCP), speaking the
Combined API.

The emulator opens a pty (``os.openpty``), keeps its slave end open and answers on the master
end, with the codec of :mod:`firmware_bridge.ndi.protocol` (the client uses the same one). It
serves INIT, RESET, COMM, VER, APIREV, BEEP, GETINFO (answered ERROR01, so newer ndicapi falls
back to VER), PHSR, PHRQ, PHF, PVWR, PINIT, PENA, PDIS, TSTART, TSTOP, BX and TX (reply options
0x0001 and 0x0800). Tracking data comes from a :class:`FrameSource`: the plant's tracker model in
``tdcr sim``, or the built-in :class:`CircleSource` (a marker on a circle at 60 Hz).

Tools: the emulator does not parse ROMs. A port whose ROM begins with the placeholder reference
ROM's name (``firmware_bridge.ndi.tools.REFERENCE_ROM_NAME``, ``roms/tdcr_base_reference.rom``)
reports the source's reference tool (``TrackerFrame.reference``: the tool fixed to the robot's
base; missing when the source has none); every other loaded port reports the tip marker. Each
port is answered by its handle, in handle order, whatever order the ROMs were loaded in;
``TrackerState.handle_order = "descending"`` hands out handles from the top (a tracker whose
replies list the tools in another order than they were loaded, for tests).

Run it alone with ``python -m simulator.ndi_emulator``; it prints ``PTY /dev/pts/N`` once it
answers (``PTY /dev/pts/N TCP tcp://127.0.0.1:PORT`` with ``--tcp PORT``), and serves until
SIGTERM or SIGINT.

Over TCP (an NDI Vega on Ethernet)
----------------------------------
With ``tcp_port`` the same :class:`TrackerState` is also served on 127.0.0.1 (only), from the
same thread: one tracker, two cables. One TCP client at a time (a second connection is closed
at once, ``tcp_refused``); a pty client and a TCP client may be connected together, and then
share the tracker (an INIT from either starts its tool ports over). TCP has no line speed and no
break: ``COMM`` is answered OKAY and changes nothing, ``--line-rate`` does not apply, and a reset
is the ``RESET`` command. Damaged replies (``corrupt_every``, ``truncate_every``) are the same
on both.

Line speed and reset without a serial break
-------------------------------------------
A pty carries no line speed and no break (``tcsendbreak`` on a pty is a no-op), so:

* The emulator keeps its own baud rate (9600 after power-up and reset; COMM changes it after
  the OKAY reply) and reads the client's speed from the pty's termios. A command that arrives
  while the two differ is dropped unanswered, as the garbled bytes on a real line would be.
* A **reset** happens on the ``RESET`` command, or on what the real clients do around a break,
  seen through the pty in packet mode (``TIOCPKT``): ndicapi (probe after a failed INIT, and
  ``ndiCommand(NULL)``) and this project's client set 9600 baud, flush their output queue
  (``TCOFLUSH``, seen as ``TIOCPKT_FLUSHWRITE``) and send the break, then wait for
  ``RESETBE6F``. So an output flush by the client, or a change of the client's speed to 9600
  while the emulator runs at another rate, followed by ``break_quiet_s`` (0.15 s) without a
  command, counts as a break: the emulator resets to 9600 and sends ``RESETBE6F``. Flushes
  that precede a command (ndicapi flushes before every command) are followed by that command
  at once and do not reset. See docs/ndi.md.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import math
import os
import select
import signal
import socket
import struct
import sys
import termios
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from firmware_bridge.ndi.protocol import (
    EMULATED_TRACKER_MARK,
    OPT_ALL_HANDLES,
    OPT_TRANSFORMS,
    PORT_ENABLED,
    PORT_INITIALIZED,
    PORT_OCCUPIED,
    PORT_OUT_OF_VOLUME,
    PVWR_CHUNK,
    ROM_MAX_BYTES,
    SUPPORTED_OPTIONS,
    Command,
    CommSettings,
    HandleState,
    HandleStatus,
    NdiCrcError,
    NdiEncodeError,
    NdiFramingError,
    TrackingReply,
    decode_command,
    encode_bx,
    encode_error_reply,
    encode_text_reply,
    encode_tx,
    format_phsr,
    parse_comm_args,
    parse_pvwr_args,
    parse_reply_option,
)
from firmware_bridge.ndi.tools import REFERENCE_ROM_NAME
from simulator.child_process import ChildService
from simulator.tracker_model import TrackerFrame

__all__ = [
    "CircleSource",
    "EmulatorProcess",
    "FrameSource",
    "NdiEmulator",
    "TrackerState",
    "main",
]

RESET_REPLY = encode_text_reply("RESET")
DEFAULT_FREEZE_TAG = "Polaris Vicra Rev 006.002"
FIRST_HANDLE = 0x01
MAX_HANDLES = 12


class FrameSource(Protocol):
    """Supplies the newest tracker frame available at time ``t_s`` (s), or None if none yet."""

    def latest(self, t_s: float) -> TrackerFrame | None: ...


@dataclass
class CircleSource:
    """A marker moving on a horizontal circle in frame T, sampled at ``rate_hz``.

    Frame k is measured at k / rate_hz and available ``latency_s`` later. The marker is hidden
    during the last ``hide_s`` of every ``hide_period_s`` and out of volume during the last
    ``oov_s`` of every ``oov_period_s`` (0 disables either).
    """

    radius_mm: float = 50.0
    period_s: float = 4.0
    center_mm: tuple[float, float, float] = (0.0, 0.0, -1000.0)
    rate_hz: float = 60.0
    latency_s: float = 0.0
    error_mm: float = 0.12
    hide_period_s: float = 0.0
    hide_s: float = 0.0
    oov_period_s: float = 0.0
    oov_s: float = 0.0
    #: the reference tool's fixed position in T (identity rotation, always seen); None: none
    reference_mm: tuple[float, float, float] | None = (120.0, -80.0, -1000.0)

    def __post_init__(self) -> None:
        if self.rate_hz <= 0 or self.period_s <= 0:
            raise ValueError(f"rate_hz ({self.rate_hz}) and period_s ({self.period_s}) must be > 0")
        for name in ("hide", "oov"):
            period, span = getattr(self, f"{name}_period_s"), getattr(self, f"{name}_s")
            if period < 0 or span < 0 or (period > 0 and span >= period):
                raise ValueError(f"{name}_s ({span}) must be >= 0 and below "
                                 f"{name}_period_s ({period})")

    @staticmethod
    def _in_window(t: float, period: float, span: float) -> bool:
        return period > 0 and span > 0 and (t % period) >= period - span

    def latest(self, t_s: float) -> TrackerFrame | None:
        """The newest frame measured no later than ``t_s - latency_s``."""
        k = math.floor((t_s - self.latency_s) * self.rate_hz + 1e-9)
        if k < 0:
            return None
        t = k / self.rate_hz
        phase = 2.0 * math.pi * t / self.period_s
        c = self.center_mm
        pos = np.array([c[0] + self.radius_mm * math.cos(phase),
                        c[1] + self.radius_mm * math.sin(phase), c[2]])
        yaw = phase / 2.0  # tool turns about z with the motion: q = (cos(phase/2), 0, 0, sin)
        quat = np.array([math.cos(yaw), 0.0, 0.0, math.sin(yaw)])
        ref = None if self.reference_mm is None else TrackerFrame(
            k, t, t + self.latency_s, True, False, np.array(self.reference_mm, dtype=float),
            np.array([1.0, 0.0, 0.0, 0.0]), self.error_mm)
        return TrackerFrame(
            frame_number=k, t_s=t, available_s=t + self.latency_s,
            visible=not self._in_window(t, self.hide_period_s, self.hide_s),
            out_of_volume=self._in_window(t, self.oov_period_s, self.oov_s),
            position_mm=pos, quaternion=quat, error_mm=self.error_mm, reference=ref)


# ----------------------------------------------------------------------------------------------
# Protocol state (no I/O)


@dataclass
class _Port:
    handle: int
    rom: bytearray = field(default_factory=lambda: bytearray(ROM_MAX_BYTES))
    rom_bytes: int = 0
    initialized: bool = False
    enabled: bool = False
    priority: str = ""

    @property
    def occupied(self) -> bool:
        return any(self.rom)

    @property
    def reference(self) -> bool:
        """The ROM written is the placeholder reference tool's: report the base reference."""
        return self.rom.startswith(REFERENCE_ROM_NAME)

    @property
    def status(self) -> int:
        return ((PORT_OCCUPIED if self.occupied else 0) | (PORT_INITIALIZED if self.initialized
                else 0) | (PORT_ENABLED if self.enabled else 0))


class TrackerState:
    """The Combined API state machine of one tracker: commands in, reply bytes out.

    ``clock()`` gives the time (s) passed to the frame source. ``baud`` is the rate the tracker
    listens at; :meth:`handle` returns the reply and, after COMM, the settings to switch to once
    the reply is sent.
    """

    def __init__(self, source: FrameSource, clock: Callable[[], float],
                 freeze_tag: str = DEFAULT_FREEZE_TAG,
                 second_tool_mm: tuple[float, float, float] | None = None) -> None:
        self.source = source
        self.clock = clock
        self.freeze_tag = freeze_tag
        #: a second tool in view (a tracked pointer on the bench, at this position in frame T):
        #: a wired port on the first handle, enabled since power-up, reported before the tool a
        #: client loads (whose handle comes after it)
        self.second_tool_mm = second_tool_mm
        #: PHRQ hands out the lowest free handle ("ascending", as a Polaris does) or the
        #: highest ("descending": replies then list the tools in the other order)
        self.handle_order = "ascending"
        self.baud = 9600
        self.resets = 0
        self.reset()
        self.resets = 0

    def reset(self) -> None:
        """Power-up state: 9600 baud, not initialized, no port handles."""
        self.baud = 9600
        self.initialized = False
        self.tracking = False
        self.ports: dict[int, _Port] = self._initial_ports()
        self.resets += 1

    def _initial_ports(self) -> dict[int, _Port]:
        """The ports after power-up or INIT: none, or the second tool's (kept through INIT, as
        a wired tool is; a client's ROM then gets the next handle)."""
        if self.second_tool_mm is None:
            return {}
        rom = bytearray(ROM_MAX_BYTES)
        rom[:8] = b"POINTER1"
        return {FIRST_HANDLE: _Port(FIRST_HANDLE, rom, 8, initialized=True, enabled=True)}

    # --- dispatch -------------------------------------------------------------------------

    def handle_line(self, line: bytes) -> tuple[bytes, CommSettings | None]:
        """Reply to one command line (CR stripped)."""
        try:
            cmd = decode_command(line)
        except NdiCrcError:
            return encode_error_reply(0x04), None
        except NdiFramingError:
            return encode_error_reply(0x01), None
        return self.handle(cmd)

    def handle(self, cmd: Command) -> tuple[bytes, CommSettings | None]:
        """Reply to a decoded command."""
        fn = getattr(self, f"_cmd_{cmd.name.lower()}", None)
        if fn is None:
            return encode_error_reply(0x01), None
        if cmd.name not in _NO_INIT_NEEDED and not self.initialized:
            return encode_error_reply(0x10), None
        result = fn(cmd.args)
        if isinstance(result, tuple):
            return result
        return result, None

    # --- commands -------------------------------------------------------------------------

    def _cmd_init(self, args: str) -> bytes:
        self.initialized = True
        self.tracking = False
        self.ports = self._initial_ports()  # INIT starts over: tools are loaded again after it
        return encode_text_reply("OKAY")

    def _cmd_reset(self, args: str) -> bytes:
        self.reset()
        return RESET_REPLY

    def _cmd_comm(self, args: str) -> bytes | tuple[bytes, CommSettings]:
        try:
            settings = parse_comm_args(args)
        except NdiFramingError:
            return encode_error_reply(0x06)
        if settings.baud not in _TERMIOS_BAUD:
            return encode_error_reply(0x06)
        return encode_text_reply("OKAY"), settings

    def _cmd_ver(self, args: str) -> bytes:
        text = (f"{self.freeze_tag.split(' Rev')[0]} Control Firmware\n"
                "NDI S/N: EMU-0001\n"
                "Characterization Date: 01/01/26\n"
                f"Freeze Tag: {self.freeze_tag}\n"
                "Freeze Date: 01/01/26\n"
                f"(C) {EMULATED_TRACKER_MARK}\n")
        return encode_text_reply(text)

    def _cmd_apirev(self, args: str) -> bytes:
        return encode_text_reply("G.001.004")

    def _cmd_beep(self, args: str) -> bytes:
        return encode_text_reply("1")

    def _cmd_getinfo(self, args: str) -> bytes:
        return encode_error_reply(0x01)

    def _port(self, text: str) -> _Port | bytes:
        try:
            handle = int(text[:2], 16)
        except ValueError:
            return encode_error_reply(0x08)
        port = self.ports.get(handle)
        return port if port is not None else encode_error_reply(0x2B)

    def _cmd_phsr(self, args: str) -> bytes:
        option = args[:2] or "00"
        ports = sorted(self.ports.values(), key=lambda p: p.handle)
        select_fn = {
            "00": lambda p: True,
            "01": lambda p: False,  # nothing ever waits to be freed here
            "02": lambda p: p.occupied and not p.initialized,
            "03": lambda p: p.initialized and not p.enabled,
            "04": lambda p: p.enabled,
        }.get(option)
        if select_fn is None:
            return encode_error_reply(0x23)
        return encode_text_reply(format_phsr([(p.handle, p.status) for p in ports
                                              if select_fn(p)]))

    def _cmd_phrq(self, args: str) -> bytes:
        if len(args) != 14:
            return encode_error_reply(0x07)
        if len(self.ports) >= MAX_HANDLES:
            return encode_error_reply(0x2D)
        if self.handle_order == "descending":
            handle = FIRST_HANDLE + MAX_HANDLES - 1
            while handle in self.ports:
                handle -= 1
        else:
            handle = FIRST_HANDLE
            while handle in self.ports:
                handle += 1
        self.ports[handle] = _Port(handle)
        return encode_text_reply(f"{handle:02X}")

    def _cmd_phf(self, args: str) -> bytes:
        port = self._port(args)
        if isinstance(port, bytes):
            return port
        del self.ports[port.handle]
        return encode_text_reply("OKAY")

    def _cmd_pvwr(self, args: str) -> bytes:
        if self.tracking:
            return encode_error_reply(0x0C)
        try:
            handle, address, data = parse_pvwr_args(args)
        except NdiFramingError:
            return encode_error_reply(0x07)
        port = self.ports.get(handle)
        if port is None:
            return encode_error_reply(0x2B)
        if address % PVWR_CHUNK or address + PVWR_CHUNK > ROM_MAX_BYTES:
            return encode_error_reply(0x23)
        port.rom[address:address + PVWR_CHUNK] = data
        port.rom_bytes = max(port.rom_bytes, address + PVWR_CHUNK)
        port.initialized = port.enabled = False
        return encode_text_reply("OKAY")

    def _cmd_pinit(self, args: str) -> bytes:
        if self.tracking:
            return encode_error_reply(0x0C)
        port = self._port(args)
        if isinstance(port, bytes):
            return port
        if not port.occupied:
            return encode_error_reply(0x0D)
        port.initialized = True
        return encode_text_reply("OKAY")

    def _cmd_pena(self, args: str) -> bytes:
        if self.tracking:
            return encode_error_reply(0x0C)
        port = self._port(args)
        if isinstance(port, bytes):
            return port
        priority = args[2:3]
        if priority not in ("S", "D", "B") or len(args) != 3:
            return encode_error_reply(0x09)
        if not port.initialized:
            return encode_error_reply(0x0E)
        port.enabled, port.priority = True, priority
        return encode_text_reply("OKAY")

    def _cmd_pdis(self, args: str) -> bytes:
        port = self._port(args)
        if isinstance(port, bytes):
            return port
        port.enabled = False
        return encode_text_reply("OKAY")

    def _cmd_tstart(self, args: str) -> bytes:
        if self.tracking:
            return encode_error_reply(0x0C)
        self.tracking = True
        return encode_text_reply("OKAY")

    def _cmd_tstop(self, args: str) -> bytes:
        self.tracking = False
        return encode_text_reply("OKAY")

    def _cmd_bx(self, args: str) -> bytes:
        return self._track(args, binary=True)

    def _cmd_tx(self, args: str) -> bytes:
        return self._track(args, binary=False)

    # --- tracking -------------------------------------------------------------------------

    def _track(self, args: str, binary: bool) -> bytes:
        if not self.tracking:
            return encode_error_reply(0x0C)
        try:
            option = parse_reply_option(args)
        except NdiFramingError:
            return encode_error_reply(0x23)
        if option & ~SUPPORTED_OPTIONS or not option & OPT_TRANSFORMS:
            return encode_error_reply(0x23)
        reply = self.tracking_reply(option)
        try:
            if binary:
                return encode_bx(reply, option)
            return encode_text_reply(encode_tx(reply, option))
        except NdiEncodeError:
            return encode_error_reply(0x1A)

    def tracking_reply(self, option: int = OPT_TRANSFORMS | OPT_ALL_HANDLES) -> TrackingReply:
        """The tracking data the tracker would report now, for every enabled handle."""
        frame = self.source.latest(self.clock())
        handles = []
        for port in sorted(self.ports.values(), key=lambda p: p.handle):
            if not port.enabled:
                if port.initialized and option & OPT_ALL_HANDLES:
                    handles.append(HandleState(port.handle, HandleStatus.DISABLED))
                continue
            status_bits = port.status
            if frame is None:
                handles.append(HandleState(port.handle, HandleStatus.MISSING,
                                           port_status=status_bits))
                continue
            # the reference tool's port reports the tool fixed to the base, the others the tip
            tool = frame.reference if port.reference else frame
            if tool is not None and tool.out_of_volume:
                status_bits |= PORT_OUT_OF_VOLUME
            report = tool is not None and tool.visible and (not tool.out_of_volume
                                                            or option & OPT_ALL_HANDLES)
            if not report:
                handles.append(HandleState(port.handle, HandleStatus.MISSING,
                                           port_status=status_bits,
                                           frame_number=int(frame.frame_number)))
                continue
            assert tool is not None
            q = [float(v) for v in tool.quaternion]
            p = [float(v) for v in tool.position_mm]
            err = float(tool.error_mm)
            if self.second_tool_mm is not None and port.handle == FIRST_HANDLE:
                q, p = [1.0, 0.0, 0.0, 0.0], [float(v) for v in self.second_tool_mm]
            if not all(math.isfinite(v) for v in (*q, *p, err)):  # no pose: report it missing
                handles.append(HandleState(port.handle, HandleStatus.MISSING,
                                           port_status=status_bits,
                                           frame_number=int(frame.frame_number)))
                continue
            handles.append(HandleState(
                port.handle, HandleStatus.VALID, (q[0], q[1], q[2], q[3]), (p[0], p[1], p[2]),
                err, status_bits, int(frame.frame_number)))
        return TrackingReply(tuple(handles), 0, binary=True)


_NO_INIT_NEEDED = {"INIT", "RESET", "COMM", "VER", "APIREV", "BEEP", "GETINFO"}

_TERMIOS_BAUD: dict[int, int] = {
    rate: getattr(termios, f"B{rate}") for rate in (9600, 19200, 38400, 57600, 115200, 230400,
                                                    921600) if hasattr(termios, f"B{rate}")}
_BAUD_OF_TERMIOS = {v: k for k, v in _TERMIOS_BAUD.items()}


# ----------------------------------------------------------------------------------------------
# pty transport


class NdiEmulator:
    """Serves a :class:`TrackerState` on a pseudo-terminal.

    ``open()`` creates the pty and returns the slave path clients open; ``serve(stop)`` answers
    until ``stop`` is set; ``start()`` does both in a daemon thread. With ``line_rate`` each
    reply is held back for the time its command and itself take on a real line at the current
    baud (10 bits/byte).
    """

    def __init__(self, source: FrameSource | None = None, *,
                 clock: Callable[[], float] | None = None, freeze_tag: str = DEFAULT_FREEZE_TAG,
                 break_quiet_s: float = 0.15, line_rate: bool = False,
                 corrupt_every: int = 0, truncate_every: int = 0,
                 second_tool_mm: tuple[float, float, float] | None = None,
                 tcp_port: int | None = None) -> None:
        if break_quiet_s <= 0:
            raise ValueError(f"break_quiet_s must be > 0, got {break_quiet_s}")
        if tcp_port is not None and not 0 <= tcp_port <= 65535:
            raise ValueError(f"tcp_port must be in 0..65535 (0: any free port), got {tcp_port}")
        if corrupt_every < 0 or truncate_every < 0:
            raise ValueError(f"corrupt_every ({corrupt_every}) and truncate_every "
                             f"({truncate_every}) must be >= 0 (0: never)")
        t0 = time.monotonic()
        self.state = TrackerState(source or CircleSource(),
                                  clock or (lambda: time.monotonic() - t0), freeze_tag,
                                  second_tool_mm)
        self.break_quiet_s = break_quiet_s
        self.line_rate = line_rate
        self.corrupt_every = corrupt_every
        self.truncate_every = truncate_every
        self.path = ""
        #: TCP port served on 127.0.0.1 (None: none; 0 until open() binds a free one, which is
        #: then kept, so a re-opened emulator comes back at the same address)
        self.tcp_port = tcp_port
        self.tcp_url = ""
        self.counters = {"commands": 0, "garbled": 0, "breaks": 0, "dropped_bytes": 0,
                         "tracking_replies": 0, "corrupted": 0, "truncated": 0,
                         "internal_errors": 0, "tcp_connections": 0, "tcp_refused": 0}
        self._master = self._slave = -1
        self._rx = bytearray()
        self._break_at: float | None = None
        self._client_speed = termios.B9600
        self._listener: socket.socket | None = None
        self._conn: socket.socket | None = None
        self._conn_rx = bytearray()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # --- lifecycle ------------------------------------------------------------------------

    def open(self) -> str:
        """Create the pty (raw, 9600 baud, packet mode on the master) and, with ``tcp_port``,
        the TCP listener on 127.0.0.1; return the slave path."""
        if self._master >= 0:
            return self.path
        if self.tcp_port is not None:
            self._listen()
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        attrs = termios.tcgetattr(self._slave)
        attrs[4] = attrs[5] = termios.B9600
        termios.tcsetattr(self._slave, termios.TCSANOW, attrs)
        fcntl.ioctl(self._master, termios.TIOCPKT, struct.pack("i", 1))
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self._client_speed = termios.B9600
        return self.path

    def _listen(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind(("127.0.0.1", self.tcp_port or 0))
            sock.listen(4)
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        self._listener = sock
        self.tcp_port = sock.getsockname()[1]
        self.tcp_url = f"tcp://127.0.0.1:{self.tcp_port}"

    def close(self) -> None:
        """Stop serving and close the pty and the TCP side (its client and its listener: a
        connection is then refused until the next open())."""
        self.stop()
        self._drop_conn()
        if self._listener is not None:
            with contextlib.suppress(OSError):
                self._listener.close()
            self._listener = None
        for fd in (self._master, self._slave):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = -1

    def start(self) -> str:
        """Open the pty (and TCP side) and serve in a daemon thread; return the slave path."""
        path = self.open()
        self._stop.clear()
        self._thread = threading.Thread(target=self.serve, args=(self._stop,),
                                        name="ndi-emulator", daemon=True)
        self._thread.start()
        return path

    def stop(self) -> None:
        """Stop the serving thread (if any)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def __enter__(self) -> NdiEmulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- serving --------------------------------------------------------------------------

    def serve(self, stop: threading.Event) -> None:
        """Answer commands until ``stop`` is set."""
        if self._master < 0:
            self.open()
        while not stop.is_set():
            watch = [self._master]
            if self._conn is not None:
                watch.append(self._conn)
            if self._listener is not None:
                watch.append(self._listener)
            ready, _, _ = select.select(watch, [], [], 0.01)
            # the client's end before a new connection: a client that closed and connects again
            # at once is served, not refused as a second one
            if self._conn is not None and self._conn in ready:
                self._serve_conn()
            if self._listener is not None and self._listener in ready:
                self._accept()
            got_data = False
            if self._master in ready:
                try:
                    packet = os.read(self._master, 4096)
                except (BlockingIOError, InterruptedError):
                    packet = b""
                except OSError:
                    break
                if packet:
                    if packet[0] == termios.TIOCPKT_DATA:
                        got_data = len(packet) > 1
                        self._rx += packet[1:]
                    elif packet[0] & termios.TIOCPKT_FLUSHWRITE:
                        self._break_at = time.monotonic()
            self._watch_speed()
            if got_data:
                self._break_at = None
                self._process_rx()
            elif self._break_at is not None and \
                    time.monotonic() - self._break_at >= self.break_quiet_s:
                self._break_at = None
                self._rx.clear()
                self.counters["breaks"] += 1
                self.state.reset()
                self._write(RESET_REPLY)

    def _watch_speed(self) -> None:
        try:
            speed = termios.tcgetattr(self._slave)[5]
        except termios.error:
            return
        if speed != self._client_speed:
            self._client_speed = speed
            if speed == termios.B9600 and self.state.baud != 9600:
                self._break_at = time.monotonic()

    # --- TCP side ---------------------------------------------------------------------------

    def _accept(self) -> None:
        assert self._listener is not None
        try:
            conn, _ = self._listener.accept()
        except OSError:  # nothing to accept after all, or the client gave up meanwhile
            return
        if self._conn is not None:  # one client at a time
            self.counters["tcp_refused"] += 1
            conn.close()
            return
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.setblocking(False)
        self.counters["tcp_connections"] += 1
        self._conn = conn
        self._conn_rx.clear()

    def _drop_conn(self) -> None:
        conn, self._conn = self._conn, None
        self._conn_rx.clear()
        if conn is not None:
            with contextlib.suppress(OSError):
                conn.close()

    def _serve_conn(self) -> None:
        assert self._conn is not None
        try:
            data = self._conn.recv(4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:  # the client closed (or reset) its connection
            self._drop_conn()
            return
        self._conn_rx += data
        while self._conn is not None and (end := self._conn_rx.find(b"\r")) >= 0:
            line = bytes(self._conn_rx[:end])
            del self._conn_rx[:end + 1]
            reply, _comm = self._answer(line)  # COMM: no line speed to change on Ethernet
            self._send_conn(reply)
        if len(self._conn_rx) > 4096:
            self.counters["dropped_bytes"] += len(self._conn_rx)
            self._conn_rx.clear()

    def _send_conn(self, data: bytes) -> None:
        deadline = time.monotonic() + 1.0
        view = memoryview(data)
        while view and self._conn is not None:
            try:
                view = view[self._conn.send(view):]
            except BlockingIOError:
                if time.monotonic() > deadline:
                    self.counters["dropped_bytes"] += len(view)
                    return
                select.select([], [self._conn], [], 0.01)
            except OSError:  # the client is gone
                self._drop_conn()

    # --- both -----------------------------------------------------------------------------

    def _answer(self, line: bytes) -> tuple[bytes, CommSettings | None]:
        """The reply to one command line (damaged when a fault is due), and COMM's settings."""
        self.counters["commands"] += 1
        try:
            reply, comm = self.state.handle_line(line)
        except Exception as exc:  # a bug here must not take the tracker off the line
            self.counters["internal_errors"] += 1
            print(f"ndi_emulator: {line[:40]!r} raised {exc!r}", file=sys.stderr, flush=True)
            reply, comm = encode_error_reply(0x1A), None
        if line[:2] in (b"BX", b"TX") and line[2:3] in (b":", b" ", b""):
            reply = self._inject_fault(reply)
        return reply, comm

    # --- pty side -------------------------------------------------------------------------

    def _process_rx(self) -> None:
        while (end := self._rx.find(b"\r")) >= 0:
            line = bytes(self._rx[:end])
            del self._rx[:end + 1]
            if _BAUD_OF_TERMIOS.get(self._client_speed) != self.state.baud:
                self.counters["garbled"] += 1  # speeds differ: a real line delivers garbage
                continue
            reply, comm = self._answer(line)
            self._write(reply, received=len(line) + 1)
            if comm is not None:
                self.state.baud = comm.baud
        if len(self._rx) > 4096:
            self.counters["dropped_bytes"] += len(self._rx)
            self._rx.clear()

    def _inject_fault(self, reply: bytes) -> bytes:
        """Damage every n-th tracking reply when asked to (tests of the client's checks)."""
        self.counters["tracking_replies"] += 1
        n = self.counters["tracking_replies"]
        if self.truncate_every and n % self.truncate_every == 0:
            self.counters["truncated"] += 1
            return reply[:len(reply) // 2]
        if self.corrupt_every and n % self.corrupt_every == 0:
            self.counters["corrupted"] += 1
            damaged = bytearray(reply)
            damaged[len(damaged) // 2] ^= 0x10  # flips a bit of the data, never the final CR
            return bytes(damaged)
        return reply

    def _write(self, data: bytes, received: int = 0) -> None:
        if self.line_rate:  # the command's and the reply's bytes at 10 bits each
            time.sleep((received + len(data)) * 10.0 / self.state.baud)
        deadline = time.monotonic() + 1.0
        view = memoryview(data)
        while view:
            try:
                n = os.write(self._master, view)
                view = view[n:]
            except BlockingIOError:
                if time.monotonic() > deadline:
                    self.counters["dropped_bytes"] += len(view)
                    return
                select.select([], [self._master], [], 0.01)


# ----------------------------------------------------------------------------------------------
# Stand-alone process


def main(argv: list[str] | None = None) -> int:
    """Run the emulator with the built-in circle source; print ``PTY path`` when ready."""
    ap = argparse.ArgumentParser(prog="python -m simulator.ndi_emulator",
                                 description="Emulated NDI Polaris on a pseudo-terminal")
    ap.add_argument("--radius-mm", type=float, default=50.0)
    ap.add_argument("--period-s", type=float, default=4.0)
    ap.add_argument("--rate-hz", type=float, default=60.0)
    ap.add_argument("--hide-period-s", type=float, default=0.0,
                    help="marker hidden during the last --hide-s of every period (0: never)")
    ap.add_argument("--hide-s", type=float, default=0.0)
    ap.add_argument("--oov-period-s", type=float, default=0.0,
                    help="marker out of volume during the last --oov-s of every period")
    ap.add_argument("--oov-s", type=float, default=0.0)
    ap.add_argument("--freeze-tag", default=DEFAULT_FREEZE_TAG,
                    help="firmware freeze tag reported by VER (clients pick BX or TX by it)")
    ap.add_argument("--break-quiet-s", type=float, default=0.15)
    ap.add_argument("--line-rate", action="store_true",
                    help="delay replies by their transmission time at the current baud")
    ap.add_argument("--corrupt-every", type=int, default=0,
                    help="flip a bit in every n-th BX/TX reply (0: never)")
    ap.add_argument("--truncate-every", type=int, default=0,
                    help="send only the first half of every n-th BX/TX reply (0: never)")
    ap.add_argument("--link", default="", help="also make a symlink to the pty at this path")
    ap.add_argument("--tcp", type=int, default=None, metavar="PORT",
                    help="also serve the tracker over TCP on 127.0.0.1:PORT, as a Vega on "
                         "Ethernet (0: any free port)")
    args = ap.parse_args(argv)
    try:
        source = CircleSource(radius_mm=args.radius_mm, period_s=args.period_s,
                              rate_hz=args.rate_hz, hide_period_s=args.hide_period_s,
                              hide_s=args.hide_s, oov_period_s=args.oov_period_s,
                              oov_s=args.oov_s)
        emulator = NdiEmulator(source, freeze_tag=args.freeze_tag,
                               break_quiet_s=args.break_quiet_s, line_rate=args.line_rate,
                               corrupt_every=args.corrupt_every,
                               truncate_every=args.truncate_every, tcp_port=args.tcp)
    except ValueError as exc:
        ap.error(str(exc))
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        path = emulator.open()
    except OSError as exc:
        print(f"ndi_emulator: cannot serve: {exc}", file=sys.stderr, flush=True)
        return 1
    if args.link:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(args.link)
        os.symlink(path, args.link)
    print(f"PTY {path}" + (f" TCP {emulator.tcp_url}" if emulator.tcp_url else ""), flush=True)
    try:
        emulator.serve(stop)
    finally:
        emulator.close()
        if args.link:
            with contextlib.suppress(OSError):
                os.unlink(args.link)
    c = emulator.counters
    print("STOPPED " + " ".join(f"{k}={v}" for k, v in c.items()), file=sys.stderr, flush=True)
    return 0


class EmulatorProcess(ChildService):
    """``python -m simulator.ndi_emulator ARGS`` in its own process; ``path`` is its pty,
    ``tcp`` its ``tcp://127.0.0.1:PORT`` (with ``--tcp PORT``; else empty).

    Use as a context manager: it waits for the ``PTY`` line (``ready_timeout_s``) and, on exit,
    sends SIGTERM and waits (then SIGKILL) so no process or pty is left behind.
    """

    def __init__(self, *args: str, ready_timeout_s: float = 20.0) -> None:
        super().__init__("simulator.ndi_emulator", args, "PTY ", ready_timeout_s)
        self.path = ""
        self.tcp = ""

    def __enter__(self) -> EmulatorProcess:
        words = self.start().split()
        self.path = words[1]
        self.tcp = words[3] if words[2:3] == ["TCP"] else ""
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def counters(self) -> dict[str, int]:
        """The STOPPED counters the process printed on exit (empty before exit)."""
        for line in self.stderr_text.splitlines():
            if line.startswith("STOPPED "):
                return {k: int(v) for k, v in (kv.split("=") for kv in line.split()[1:])}
        return {}


if __name__ == "__main__":
    sys.exit(main())
