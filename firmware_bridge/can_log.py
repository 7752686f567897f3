"""CAN log of a run: every frame sent and received on the drives' bus, in ``candump -L`` format.

:class:`LoggedBus` wraps the python-can bus the drives use; its ``send`` and ``recv`` hand each
frame to a :class:`CanLog` and return. :meth:`CanLog.put` packs the frame into one slot of a
preallocated ring (one ``struct.pack_into``; no allocation, no I/O) and returns at once; when
the ring is full the frame is dropped and counted (:attr:`CanLog.dropped`). A lock orders the
producers (the loop thread; during bring-up also the canopen notifier thread); the consumer
never takes it, so in the cyclic phase it is uncontended.

A writer thread drains the ring every ``write_interval_s`` (0.25 s), puts the frames in time
order, formats them with python-can's :class:`can.CanutilsLogWriter` into memory (chunks of
:data:`CHUNK` frames, letting the loop thread have the GIL between chunks) and appends whole
lines to the file with ``os.write``; it calls ``os.fsync`` at least every ``fsync_interval_s``
(0.5 s) and on :meth:`CanLog.close`. Time order: a received frame enters the ring when the loop
polls, up to a cycle after its receive timestamp and after frames sent meanwhile, so the writer
holds the newest :data:`HOLD_S` (0.25 s) of frames back until later ones are in and sorts.
A crash of the process loses only the frames not yet written (at most about half a second);
the file only ever holds complete lines (a crash during a write can leave one partial last
line, which :func:`read_can_log` skips).

Lines: ``(1765630000.123456) can0 201#0F00E8030000 T`` -- wall-clock time in s (sent frames:
when ``send`` was called; received: the bus's receive timestamp), the channel name, COB-ID and
data in hex, ``T`` sent by this process / ``R`` received. Read it with
``can.LogReader("can.log")`` (or :func:`read_can_log`), replay it with
``python -m can.player can.log`` or can-utils' ``canplayer -I can.log``. Classic CAN only
(CANopen): a frame with more than 8 data bytes is counted in ``dropped``, not logged.
"""

from __future__ import annotations

import bisect
import io
import struct
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can

from firmware_bridge.file_writer import BackgroundFileWriter

__all__ = [
    "CHUNK",
    "DEFAULT_CAPACITY",
    "HOLD_S",
    "CanLog",
    "CanLogError",
    "LoggedBus",
    "can_log_counts",
    "channel_name",
    "cob_kind",
    "read_can_log",
]

#: frames: ~3,500 frames/s at 250 Hz with 4 drives, so ~4.7 s of traffic, far more than one
#: write interval (24 bytes a frame: 393 kB)
DEFAULT_CAPACITY = 16384
CHUNK = 256  # frames formatted per GIL hold in the writer thread
HOLD_S = 0.25  # newest frames kept back for sorting: far more than a received frame waits
_REC = struct.Struct("<dIBB8sxx")  # time s, arbitration id, flags, dlc, data (24 bytes)
_TX, _EXT, _RTR, _ERR = 1, 2, 4, 8


def _ts(rec: tuple) -> float:
    return rec[0]


class CanLogError(RuntimeError):
    """The CAN log cannot be created, is used after close, or writing it failed."""


def channel_name(interface: str, channel: str) -> str:
    """The channel name written on each line: the SocketCAN interface (``can0``), else the
    transport (``remote``, ``virtual``), so that ``canplayer`` can map it to an interface."""
    if interface == "socketcan":
        return channel
    return interface


class CanLog(BackgroundFileWriter):
    """``can.log`` fed through a preallocated ring, written by its own thread.

    The file must not exist (one file per run). ``capacity`` is the ring size in frames;
    ``channel`` the name written on each line (:func:`channel_name`).
    """

    what = "CAN log"
    error_type = CanLogError

    def __init__(self, path: str | Path, channel: str = "can0", capacity: int = DEFAULT_CAPACITY,
                 *, write_interval_s: float = 0.25, fsync_interval_s: float = 0.5) -> None:
        if not channel or any(c.isspace() for c in channel):
            raise CanLogError(f"channel name {channel!r}: needs one word (e.g. can0)")
        self._open(path, capacity, write_interval_s, fsync_interval_s)
        self.channel = channel
        self._buf = bytearray(capacity * _REC.size)
        self._lock = threading.Lock()
        self._head = 0  # frames put (under the lock)
        self._tail = 0  # frames drained (writer thread only)
        self.dropped = 0  # frames refused: ring full, or not classic CAN
        self.written = 0  # frames in the file
        self.written_tx = 0
        self.written_rx = 0
        self._held: list[tuple] = []  # drained, not yet written (newest HOLD_S), time order
        self._text = io.StringIO()
        self._writer = can.CanutilsLogWriter(self._text, channel=channel)
        self._start("can-log-writer")

    # ------------------------------------------------------------------- producer side

    def put(self, msg: can.Message, tx: bool, t_s: float = 0.0) -> bool:
        """Record one frame (``tx``: sent by this process) at wall-clock time ``t_s`` (0: now
        for a sent frame, its receive timestamp for a received one); False when dropped
        (counted). Never blocks on I/O, never allocates; the caller may reuse the frame."""
        data = msg.data
        if len(data) > 8:
            self.dropped += 1
            return False
        if tx:
            ts = t_s or time.time()
            flags = _TX
        else:
            ts = t_s or msg.timestamp or time.time()
            flags = 0
        if msg.is_extended_id:
            flags |= _EXT
        if msg.is_remote_frame:
            flags |= _RTR
        if msg.is_error_frame:
            flags |= _ERR
        with self._lock:
            head = self._head
            if head - self._tail >= self.capacity:
                self.dropped += 1
                return False
            _REC.pack_into(self._buf, (head % self.capacity) * _REC.size, ts,
                           msg.arbitration_id, flags, msg.dlc, data)
            self._head = head + 1  # published after the slot is written
        return True

    @property
    def captured(self) -> int:
        """Frames put into the ring so far (not counting dropped ones)."""
        return self._head

    @property
    def pending(self) -> int:
        """Frames in the ring not yet written."""
        return self._head - self._tail

    def stats(self) -> dict[str, Any]:
        """Counts for the run summary: file name, frames written (sent / received), dropped."""
        return {"file": self.path.name, "channel": self.channel, "frames": self.written,
                "tx": self.written_tx, "rx": self.written_rx, "dropped": self.dropped,
                "complete": self.dropped == 0 and self.error is None,
                "ring_capacity": self.capacity}

    # ------------------------------------------------------------------- writer side

    def _drain(self, final: bool = False) -> None:
        """Move the ring into the held list, write what is older than HOLD_S (all: final)."""
        head, tail, cap, size = self._head, self._tail, self.capacity, _REC.size
        if head != tail:
            i, j = tail % cap, head % cap
            if i < j:
                block = bytes(self._buf[i * size:j * size])
            else:
                block = bytes(self._buf[i * size:]) + bytes(self._buf[:j * size])
            self._tail = head  # the slots are free again once copied
            self._held.extend(_REC.iter_unpack(block))
            self._held.sort(key=_ts)  # stable: equal times keep capture order
        if not self._held:
            return
        n = len(self._held) if final else \
            bisect.bisect_left(self._held, time.time() - HOLD_S, key=_ts)
        frames, self._held = self._held[:n], self._held[n:]
        for k in range(0, len(frames), CHUNK):
            for ts, arb, flags, dlc, data in frames[k:k + CHUNK]:
                rtr = bool(flags & _RTR)
                self._writer.on_message_received(can.Message(
                    timestamp=ts, arbitration_id=arb, is_extended_id=bool(flags & _EXT),
                    is_remote_frame=rtr, is_error_frame=bool(flags & _ERR), dlc=dlc,
                    data=None if rtr else data[:dlc], is_rx=not flags & _TX,
                    check=False))
                if flags & _TX:
                    self.written_tx += 1
                else:
                    self.written_rx += 1
            text = self._text.getvalue()
            self._text.seek(0)
            self._text.truncate()
            self._write_all(text.encode())
            self.written = self.written_tx + self.written_rx
            time.sleep(0)  # let the loop thread have the GIL between chunks


class LoggedBus:
    """A python-can bus whose ``send`` and ``recv`` also record each frame in a :class:`CanLog`.

    Everything else (``fileno``, ``shutdown``, ``channel_info``, ...) is the wrapped bus's.
    A send that raises is not logged (the frame never went out). ``send_periodic`` goes
    straight to the wrapped bus and is not logged (nothing here uses it).
    """

    def __init__(self, bus: can.BusABC, log: CanLog) -> None:
        self.wrapped = bus
        self.log = log
        self._send = bus.send
        self._recv = bus.recv
        self._put = log.put

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send on the wrapped bus, then record the frame as sent at the time send began
        (before any reply to it can have been received)."""
        t = time.time()
        self._send(msg, timeout)
        self._put(msg, True, t)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """Receive from the wrapped bus (``timeout`` s, None: wait); record what came."""
        msg = self._recv(timeout)
        if msg is not None:
            self._put(msg, False)
        return msg

    def __getattr__(self, name: str) -> Any:
        return getattr(self.wrapped, name)

    def __enter__(self) -> LoggedBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.wrapped.shutdown()


# ---------------------------------------------------------------------------- reading


def read_can_log(path: str | Path) -> Iterator[can.Message]:
    """The frames of a CAN log through python-can's reader (``is_rx`` False for sent ones).
    A last line without its newline (a crash during a write) is left out."""
    text = Path(path).read_text()
    complete = text[:text.rfind("\n") + 1]
    yield from can.CanutilsLogReader(io.StringIO(complete))


def cob_kind(can_id: int) -> str:
    """The CANopen object a standard COB-ID carries (CiA 301 predefined connection set)."""
    if can_id == 0x000:
        return "NMT"
    if can_id == 0x080:
        return "SYNC"
    fn, node = can_id & 0x780, can_id & 0x07F
    if node == 0:
        return "other"
    return {0x080: "EMCY", 0x180: "TPDO1", 0x280: "TPDO2", 0x380: "TPDO3", 0x480: "TPDO4",
            0x200: "RPDO1", 0x300: "RPDO2", 0x400: "RPDO3", 0x500: "RPDO4",
            0x580: "SDO reply", 0x600: "SDO request", 0x700: "heartbeat"}.get(fn, "other")


def can_log_counts(path: str | Path) -> dict[str, int]:
    """Frames in a CAN log by CANopen object (:func:`cob_kind`) plus ``total``, ``tx``, ``rx``
    and ``bad_lines`` (lines that do not parse). A fast text scan for reports."""
    counts: dict[str, int] = {"total": 0, "tx": 0, "rx": 0, "bad_lines": 0}
    with open(path, encoding="ascii", errors="replace") as fh:
        for line in fh:
            if not line.endswith("\n"):  # a partial last line
                continue
            parts = line.split()
            if not parts:
                continue
            try:
                can_id = int(parts[2].split("#", 1)[0], 16)
            except (IndexError, ValueError):
                counts["bad_lines"] += 1
                continue
            kind = cob_kind(can_id) if can_id <= 0x7FF else "other"
            counts[kind] = counts.get(kind, 0) + 1
            counts["total"] += 1
            counts["tx" if parts[-1] == "T" else "rx"] += 1
    return counts
