"""NDI Polaris client (Combined API) on a serial port or, for a Vega, over TCP, with pipelined
tracking requests.

Bring-up calls block (``connect``, ``load_tool``, ``start_tracking``); tracking in the control
loop does not: each tick calls :meth:`NdiClient.poll` (reads whatever has arrived, returns the
newest complete frame or None) and :meth:`NdiClient.request` (writes ``BX:0801``/``TX:0801``
unless a request is still outstanding). Every reply's CRC is checked; damaged or truncated
replies are counted in :attr:`NdiClient.stats` and skipped in the loop, raised in blocking calls.

The port is a serial device (pyserial; a real Polaris, or the emulator's pty) or
``tcp://HOST[:PORT]`` (an NDI Vega over Ethernet, port 8765 by default; :mod:`.tcp`). Both are
read and written the same way, through their non-blocking descriptor; over TCP there is no line
speed and no break, so ``connect`` sends INIT only and ``reset`` the RESET command.

Units: positions in mm in the tracker frame T, quaternions (q0, qx, qy, qz), times in s on the
host's monotonic clock. Measurement time is the tracker's frame number (60 Hz), not arrival.
"""

from __future__ import annotations

import os
import select
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import serial

from firmware_bridge.ndi.protocol import (
    OPT_ALL_HANDLES,
    OPT_TRANSFORMS,
    PVWR_CHUNK,
    ROM_MAX_BYTES,
    CommSettings,
    NdiCrcError,
    NdiErrorReply,
    NdiFramingError,
    NdiProtocolError,
    NdiTimeout,
    NdiTruncatedReply,
    RawReply,
    ReplyStream,
    TrackingReply,
    decode_bx_body,
    decode_tx,
    encode_command,
    format_comm_args,
    format_pvwr_args,
    parse_error_reply,
    parse_phrq,
    parse_phsr,
)
from firmware_bridge.ndi.tcp import TcpLine, is_tcp_port
from firmware_bridge.ndi.tools import ToolHandles, reference_rom_source

__all__ = [
    "LOCKSTEP_REPLY_WAIT_S",
    "ClientStats",
    "NdiClient",
    "RigWithTracker",
    "ToolHandles",
    "TrackerSettings",
    "TrackingSample",
    "connect_from_rig",
]

TRACKING_OPTION = OPT_TRANSFORMS | OPT_ALL_HANDLES
#: lockstep: longest wall-clock wait for a tracking reply before the next SYNC (s). Generous:
#: on a loaded machine the emulator may be descheduled for tens of ms, and a reply taken a tick
#: late makes a lockstep run differ from the last.
LOCKSTEP_REPLY_WAIT_S = 1.0


class TrackerSettings(Protocol):
    """The tracker's settings :func:`connect_from_rig` reads (the rig file's ``[tracker]``)."""

    port: str
    baud: int
    tool_rom: str
    request_timeout_s: float
    reference_rom: str


class RigWithTracker(Protocol):
    """A rig configuration with a ``tracker`` section (``controller.rig_config.RigConfig``)."""

    @property
    def tracker(self) -> TrackerSettings: ...


@dataclass
class ClientStats:
    """Counters of what the client received (all since open)."""

    replies: int = 0
    frames: int = 0
    crc_errors: int = 0
    framing_errors: int = 0
    truncated: int = 0
    error_replies: int = 0
    timeouts: int = 0
    unexpected: int = 0
    write_blocked: int = 0  # tracking requests not sent: the line's output buffer was full

    def count(self, err: NdiProtocolError) -> None:
        """Count one protocol error by kind."""
        if isinstance(err, NdiCrcError):
            self.crc_errors += 1
        elif isinstance(err, NdiTruncatedReply):
            self.truncated += 1
        elif isinstance(err, NdiErrorReply):
            self.error_replies += 1
        elif isinstance(err, NdiTimeout):
            self.timeouts += 1
        else:
            self.framing_errors += 1


@dataclass(frozen=True)
class TrackingSample:
    """A tracking reply with the host times (monotonic s) its request left and it arrived."""

    reply: TrackingReply
    request_s: float
    received_s: float


@dataclass
class _Pending:
    mode: str
    option: int
    sent_s: float


class NdiClient:
    """Client of one tracker on a serial port (a real one, or the emulator's pty) or at a TCP
    address ``tcp://HOST[:PORT]`` (a Vega over Ethernet; ``connect_timeout_s`` bounds the
    connection; refused, unanswered or lost connections raise OSError, as a gone serial port).

    ``timeout_s`` bounds a blocking command (set-up: INIT, tool loading); ``request_timeout_s``
    (default ``timeout_s``) how long a pipelined tracking request may stay unanswered before it
    is counted as a timeout and sent again; ``reset_timeout_s`` bounds the wait for RESETBE6F
    after a break. The port opens at 9600 baud, the tracker's default. The pipelined calls the
    control loop makes (:meth:`request`, :meth:`poll`) never block: a request the line cannot
    take at once is not sent (``stats.write_blocked``) and goes at the next call. ``baud`` is
    the line speed (0 over TCP, which has none).
    """

    def __init__(self, port: str, timeout_s: float = 1.0, reset_timeout_s: float = 5.0,
                 request_timeout_s: float | None = None, connect_timeout_s: float = 2.0
                 ) -> None:
        request_timeout_s = timeout_s if request_timeout_s is None else request_timeout_s
        if timeout_s <= 0 or reset_timeout_s <= 0 or request_timeout_s <= 0:
            raise ValueError(f"timeouts must be > 0 (timeout_s={timeout_s}, "
                             f"reset_timeout_s={reset_timeout_s}, "
                             f"request_timeout_s={request_timeout_s})")
        self.port = port
        self.timeout_s = timeout_s
        self.request_timeout_s = request_timeout_s
        self.reset_timeout_s = reset_timeout_s
        self.stats = ClientStats()
        self.last_error: NdiProtocolError | None = None
        #: True over TCP (a Vega on Ethernet): no line speed, no break
        self.tcp = is_tcp_port(port)
        self._ser: serial.Serial | TcpLine
        if self.tcp:
            self._ser = TcpLine(port, connect_timeout_s=connect_timeout_s, write_timeout_s=1.0)
            self._where = f"tracker at {self._ser.url}"
            self.baud = 0
        else:
            try:
                self._ser = serial.Serial(self.port, baudrate=9600, timeout=0, write_timeout=1.0)
            except serial.SerialException as exc:
                raise OSError(f"cannot open NDI serial port {self.port!r}: {exc}") from exc
            self._where = f"NDI serial port {self.port!r}"
            self.baud = 9600
        self._fd = self._ser.fileno()
        self._stream = ReplyStream()
        self._pending: _Pending | None = None
        self._requests: dict[tuple[str, int], bytes] = {}

    # --- lifecycle ------------------------------------------------------------------------

    def close(self) -> None:
        """Close the port (tracking is left as it is; call stop_tracking first if wanted)."""
        if self._ser.is_open:
            self._ser.close()

    def __enter__(self) -> NdiClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- low level ------------------------------------------------------------------------

    def _read_now(self, readable: bool = False) -> None:
        """Take what has arrived. ``readable``: select() said the port is readable, so no data
        at all means a hang-up (as pyserial reads it: the device was unplugged). Over TCP no
        data is always the end of the connection (nothing to read raises BlockingIOError)."""
        # pyserial keeps its fd non-blocking (TcpLine too); a plain read skips its select/timeout
        # machinery
        try:
            data = os.read(self._fd, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            raise OSError(f"{self._where} read failed: {exc}") from exc
        if data:
            self._stream.feed(data)
        elif self.tcp:
            raise OSError(f"{self._where}: the tracker closed the connection (switched off, "
                          "restarted, or the cable pulled)")
        elif readable:
            raise OSError(f"{self._where} reports data to read but returned "
                          "none: the device is gone (unplugged or closed)")

    def _wait_readable(self, deadline: float) -> bool:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return False
        ready, _, _ = select.select([self._fd], [], [], remaining)
        return bool(ready)

    def _note(self, err: NdiProtocolError) -> None:
        self.stats.count(err)
        self.last_error = err

    def _settle_pending(self) -> None:
        """Before a blocking command: let an outstanding tracking reply arrive (or time out)."""
        if self._pending is None:
            return
        deadline = self._pending.sent_s + self.timeout_s
        while self._pending is not None:
            self.poll()
            if self._pending is None or not self._wait_readable(deadline):
                break
        if self._pending is not None:
            self._note(NdiTimeout(f"no reply to {self._pending.mode} within {self.timeout_s} s"))
            self._pending = None

    def _drop_stale(self) -> None:
        for item in self._stream.discard_partial():
            if isinstance(item, NdiProtocolError):
                self._note(item)
            else:
                self.stats.unexpected += 1

    def _next_raw(self, timeout_s: float, what: str) -> RawReply:
        deadline = time.monotonic() + timeout_s
        while True:
            item = self._stream.next()
            if item is None:
                if not self._wait_readable(deadline):
                    got = self._stream.pending
                    err = NdiTimeout(f"no complete reply to {what} within {timeout_s} s"
                                     f" ({got} byte(s) of a reply received)")
                    self._note(err)
                    self._drop_stale()
                    raise err
                self._read_now()
                continue
            if isinstance(item, NdiCrcError):
                self._note(item)
                raise NdiCrcError(f"reply to {what}: {item}")
            if isinstance(item, NdiProtocolError):
                self._note(item)  # stray or damaged bytes before the reply; keep waiting
                continue
            self.stats.replies += 1
            return item

    def command(self, name: str, args: str = "", *, timeout_s: float | None = None) -> str:
        """Send ``NAME:args`` and return the reply text (CRC checked and stripped).

        Raises NdiErrorReply for ``ERRORxx``, NdiCrcError for a damaged reply, NdiTimeout when
        nothing complete arrives in time.
        """
        self._settle_pending()
        self._drop_stale()
        self._ser.reset_input_buffer()
        frame = encode_command(name, args)
        self._ser.write(frame)
        what = frame[:-5].decode("ascii")
        raw = self._next_raw(timeout_s or self.timeout_s, what)
        if raw.binary:
            self.stats.unexpected += 1
            raise NdiFramingError(f"binary reply to {what}")
        err = parse_error_reply(raw.text, what)
        if err is not None:
            self._note(err)
            raise err
        return raw.text

    # --- bring-up -------------------------------------------------------------------------

    def reset(self) -> None:
        """Reset the tracker with a serial break (9600 baud afterwards); expects RESETBE6F.
        Over TCP, where there is no break, with the RESET command."""
        self._pending = None
        if self.tcp:
            self._stream = ReplyStream()
            reply = self.command("RESET", timeout_s=self.reset_timeout_s)
            if reply != "RESET":
                raise NdiFramingError(f"expected RESET after the RESET command, got {reply!r}")
            return
        self._ser.baudrate = self.baud = 9600
        self._ser.reset_input_buffer()
        self._ser.reset_output_buffer()
        self._stream = ReplyStream()
        self._ser.send_break(0.25)
        raw = self._next_raw(self.reset_timeout_s, "serial break")
        if raw.binary or raw.text != "RESET":
            raise NdiFramingError(f"expected RESET after the break, got {raw.text!r}")

    def init(self, timeout_s: float | None = None) -> None:
        """INIT: initialise the measurement system (a late RESET reply in between is skipped)."""
        reply = self.command("INIT", timeout_s=timeout_s)
        if reply == "RESET":  # a reset announced itself after our flush: INIT's OKAY follows
            reply = self._next_raw(timeout_s or self.timeout_s, "INIT").text
        if reply != "OKAY":
            raise NdiFramingError(f"INIT answered {reply!r}, expected OKAY")

    def set_baud(self, baud: int) -> None:
        """COMM to ``baud`` (8N1, no handshake), then switch the port to it (serial only)."""
        if self.tcp:
            raise ValueError(f"{self._where}: a TCP line has no baud rate to set")
        self.command("COMM", format_comm_args(CommSettings(baud)))
        time.sleep(0.1)  # NDI: give the tracker time to switch before talking at the new rate
        self._ser.baudrate = self.baud = baud

    def connect(self, baud: int = 115200) -> None:
        """INIT (with a reset first if the tracker does not answer at 9600), then COMM.

        Over TCP: INIT only (``baud`` is not used; a Vega that does not answer INIT raises
        NdiTimeout: no break can wake it)."""
        if self.tcp:
            self.init()
            return
        try:
            self.init(timeout_s=min(self.timeout_s, 0.5))
        except NdiTimeout:
            self.reset()
            self.init()
        if baud != 9600:
            self.set_baud(baud)

    def version(self, processor: int = 0) -> str:
        """VER reply text (firmware description, several lines)."""
        return self.command("VER", str(processor))

    def api_revision(self) -> str:
        """APIREV reply, e.g. ``G.001.004``."""
        return self.command("APIREV")

    def port_handles(self, option: str = "00") -> list[tuple[int, int]]:
        """PHSR: (handle, port status) pairs. 00 all, 01 to free, 02 uninitialised,
        03 not enabled, 04 enabled."""
        return parse_phsr(self.command("PHSR", option))

    def free_stale_handles(self) -> int:
        """PHF every handle that PHSR:01 lists as waiting to be freed; return how many."""
        handles = self.port_handles("01")
        for h, _ in handles:
            self.command("PHF", f"{h:02X}")
        return len(handles)

    def load_tool(self, rom: bytes | str | Path, priority: str = "D") -> int:
        """Upload a tool ROM (PHRQ, PVWR in 64-byte chunks), PINIT and PENA; return the handle.

        ``priority``: S static, D dynamic, B button box.
        """
        data = rom if isinstance(rom, bytes) else Path(rom).read_bytes()
        if not 0 < len(data) <= ROM_MAX_BYTES:
            raise ValueError(f"tool ROM is {len(data)} bytes; it must be 1..{ROM_MAX_BYTES}")
        if priority not in ("S", "D", "B"):
            raise ValueError(f"tracking priority {priority!r} must be S, D or B")
        handle = parse_phrq(self.command("PHRQ", "*********1****"))
        for address in range(0, len(data), PVWR_CHUNK):
            self.command("PVWR", format_pvwr_args(handle, address,
                                                  data[address:address + PVWR_CHUNK]))
        self.command("PINIT", f"{handle:02X}")
        self.command("PENA", f"{handle:02X}{priority}")
        return handle

    def start_tracking(self) -> None:
        """TSTART."""
        self.command("TSTART")

    def stop_tracking(self) -> None:
        """TSTOP (waits for an outstanding tracking reply first)."""
        self.command("TSTOP")

    # --- pipelined tracking -----------------------------------------------------------------

    @property
    def outstanding(self) -> bool:
        """True while a tracking request waits for its reply."""
        return self._pending is not None

    def wait_reply(self, timeout_s: float = LOCKSTEP_REPLY_WAIT_S) -> bool:
        """Block up to ``timeout_s`` until the outstanding request's reply is complete in the
        buffer, or damaged bytes in its place are (lockstep simulation only: a real-time loop
        never waits on the line). True when it is; :meth:`poll` then takes it.

        Waiting for the whole reply, not its first bytes, keeps a loaded machine (a reply that
        crosses the pty in two pieces, or late) from moving a frame to the next tick."""
        if self._pending is None:
            return False
        deadline = time.monotonic() + timeout_s
        readable = False
        while True:
            self._read_now(readable)
            if self._stream.has_reply():
                return True
            readable = self._wait_readable(deadline)
            if not readable:
                return False

    def request(self, mode: str = "BX", option: int = TRACKING_OPTION) -> bool:
        """Write a tracking request unless one is outstanding; return True if written.

        An outstanding request older than ``request_timeout_s`` is counted as a timeout and
        replaced. Never blocks: when the line's output buffer is full the request is not
        written (counted in ``stats.write_blocked``; False). OSError when the port is gone.
        """
        if mode not in ("BX", "TX"):
            raise ValueError(f"tracking mode {mode!r} must be 'BX' or 'TX'")
        now = time.monotonic()
        if self._pending is not None:
            if now - self._pending.sent_s < self.request_timeout_s:
                return False
            self._note(NdiTimeout(f"no reply to {self._pending.mode} within "
                                  f"{self.request_timeout_s} s"))
            self._pending = None
        if self._stream.pending:  # bytes of no complete reply: stale now, like ndicapi's flush
            self._read_now()
            self._absorb(self._stream.discard_partial(), now)
        frame = self._requests.get((mode, option))
        if frame is None:
            frame = self._requests[(mode, option)] = encode_command(mode, f"{option:04X}")
        # the fd is non-blocking (pyserial's write would wait up to its write timeout)
        try:
            n = os.write(self._fd, frame)
        except BlockingIOError:
            n = 0
        except OSError as exc:
            raise OSError(f"{self._where} write failed: {exc}") from exc
        if n < len(frame):  # a request cut short is answered with an error reply, if at all
            self.stats.write_blocked += 1
            return False
        self._pending = _Pending(mode, option, now)
        return True

    def poll(self) -> TrackingSample | None:
        """Read what has arrived without waiting; return the newest complete frame or None."""
        self._read_now()
        return self._absorb(self._stream.drain(), time.monotonic())

    def _absorb(self, items: list[RawReply | NdiProtocolError],
                now: float) -> TrackingSample | None:
        newest = None
        for item in items:
            if isinstance(item, NdiProtocolError):
                self._note(item)
                if isinstance(item, NdiCrcError):
                    self._pending = None  # the reply came, damaged: the next request may go
                continue
            self.stats.replies += 1
            pending, self._pending = self._pending, None
            if pending is None:
                self.stats.unexpected += 1
                continue
            try:
                err = None if item.binary else parse_error_reply(item.text, pending.mode)
                if err is not None:
                    raise err
                if pending.mode == "BX" and item.binary:
                    reply = decode_bx_body(item.body, pending.option)
                elif pending.mode == "TX" and not item.binary:
                    reply = decode_tx(item.text, pending.option)
                else:
                    raise NdiFramingError(f"{'binary' if item.binary else 'ASCII'} reply to "
                                          f"{pending.mode}")
            except NdiProtocolError as exc:
                self._note(exc)
                continue
            self.stats.frames += 1
            newest = TrackingSample(reply, pending.sent_s, now)
        return newest

    def read_frame(self, mode: str = "BX", option: int = TRACKING_OPTION,
                   timeout_s: float | None = None) -> TrackingSample:
        """Blocking convenience: one request, wait for its frame. Raises NdiTimeout."""
        self._settle_pending()
        deadline = time.monotonic() + (timeout_s or self.timeout_s)
        self.request(mode, option)
        while True:
            sample = self.poll()
            if sample is not None:
                return sample
            if self._pending is None:  # answered, but damaged or an ERROR: raise that
                err = self.last_error or NdiFramingError("tracking reply rejected")
                raise err
            if not self._wait_readable(deadline):
                self._pending = None
                err = NdiTimeout(f"no {mode} reply within {timeout_s or self.timeout_s} s")
                self._note(err)
                raise err


def connect_from_rig(rig: RigWithTracker, port: str | None = None, timeout_s: float = 1.0
                     ) -> tuple[NdiClient, ToolHandles]:
    """Open ``rig.tracker.port`` (or ``port``: a serial device or ``tcp://HOST[:PORT]``),
    connect (at ``rig.tracker.baud`` on a serial line; INIT only over TCP), load the tool
    ROM (``rig.tracker.tool_rom``, or the placeholder when empty) and start tracking. Set-up
    commands wait up to ``timeout_s``; tracking requests are resent after
    ``rig.tracker.request_timeout_s``.

    With ``rig.tracker.reference_rom`` (``firmware_bridge.ndi.tools.reference_rom_source``) the
    reference tool's ROM is loaded too, after the tip's, on a port handle of its own.

    Returns the client and the tools' port handles (:class:`ToolHandles`: each the handle PHRQ
    gave its ROM; the loop reads each tool's frame by its handle, never by reply order).
    """
    from firmware_bridge.ndi import default_rom_path

    tracker = rig.tracker
    reference = reference_rom_source(getattr(tracker, "reference_rom", ""))
    client = NdiClient(port or tracker.port, timeout_s=timeout_s,
                       request_timeout_s=float(tracker.request_timeout_s))
    try:
        client.connect(int(tracker.baud))
        tip = client.load_tool(tracker.tool_rom or default_rom_path())
        ref = None if reference is None else client.load_tool(_rom_bytes(reference, "reference"))
        handles = ToolHandles(tip, ref)
        client.start_tracking()
    except BaseException:
        client.close()
        raise
    return client, handles


def _rom_bytes(path: str, what: str) -> bytes:
    """A ROM file's bytes; OSError naming the tool and the rig key when it cannot be read."""
    try:
        return Path(path).read_bytes()
    except OSError as exc:
        raise OSError(f"cannot read the {what} tool's ROM {path!r} ([tracker] {what}_rom): "
                      f"{exc}") from exc
