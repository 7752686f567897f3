"""NDI Combined API: the one encoding of commands and replies, shared by client and emulator.

Wire format (serial, 8N1):

* command: ``NAME:args`` + CRC (4 upper-case hex digits over everything before it) + CR. The
  older form ``NAME args`` + CR carries no CRC; the emulator accepts both.
* ASCII reply: text + CRC (4 hex digits over the text) + CR. ``ERRORxx`` reports error code xx.
* BX binary reply: ``C4 A5`` (0xA5C4 little-endian), body length (u16 LE), header CRC (u16 LE over
  the first four bytes), body, body CRC (u16 LE over the body). All multi-byte fields little-endian.

Tracking data, per port handle, for reply option 0x0001 (transforms) [+ 0x0800, also report tools
that are out of volume]:

* BX: handle (u8), handle status (u8: 0x01 valid, 0x02 missing, 0x04 disabled); when valid
  q0 qx qy qz tx ty tz error as float32 (translation and error in mm); unless disabled, port status
  (u32) and frame number (u32). After the handles: system status (u16).
* TX: handle count (2 hex), then per handle: handle (2 hex), the transform as fixed-width signed
  decimals (quaternion in 1e-4, translation in 0.01 mm, error in 1e-4 mm: 51 characters) or
  ``MISSING``, then port status (8 hex) and frame number (8 hex), then LF; ``DISABLED`` has no
  status or frame. After the handles: system status (4 hex).

Frames: positions are in the tracker frame T, in mm; quaternions are (q0, qx, qy, qz) rotating
tool coordinates into T. The frame number counts at the tracker's 60 Hz on the tracker's clock.
"""

from __future__ import annotations

import math
import struct
from collections import deque
from dataclasses import dataclass
from enum import IntEnum

from firmware_bridge.ndi.crc import crc16, crc16_hex

__all__ = [
    "BAUD_CODES",
    "BX_START",
    "CR",
    "EMULATED_TRACKER_MARK",
    "ERROR_NAMES",
    "OPT_ALL_HANDLES",
    "OPT_TRANSFORMS",
    "PORT_ENABLED",
    "PORT_INITIALIZED",
    "PORT_OCCUPIED",
    "PORT_OUT_OF_VOLUME",
    "PORT_PARTIALLY_OUT_OF_VOLUME",
    "PVWR_CHUNK",
    "ROM_MAX_BYTES",
    "SUPPORTED_OPTIONS",
    "CommSettings",
    "Command",
    "HandleState",
    "HandleStatus",
    "NdiCrcError",
    "NdiEncodeError",
    "NdiErrorReply",
    "NdiFramingError",
    "NdiProtocolError",
    "NdiTimeout",
    "NdiTruncatedReply",
    "RawReply",
    "ReplyStream",
    "TrackingReply",
    "decode_bx",
    "decode_bx_body",
    "decode_command",
    "decode_text_reply",
    "decode_tx",
    "encode_bx",
    "encode_command",
    "encode_error_reply",
    "encode_text_reply",
    "encode_tx",
    "error_name",
    "format_comm_args",
    "format_phsr",
    "format_pvwr_args",
    "is_emulated_tracker",
    "parse_comm_args",
    "parse_error_reply",
    "parse_phrq",
    "parse_phsr",
    "parse_pvwr_args",
    "parse_reply_option",
]

CR = b"\r"
_HEX_DIGITS = frozenset("0123456789ABCDEFabcdef")
_DEC_DIGITS = frozenset("0123456789")
BX_START = 0xA5C4
BX_START_BYTES = b"\xc4\xa5"
MAX_REPLY_BYTES = 4096  # longest reply the stream parser waits for (ndicapi's buffer is 2 kB)

OPT_TRANSFORMS = 0x0001  # reply option: transforms and status
OPT_ALL_HANDLES = 0x0800  # reply option: also report handles not normally reported
SUPPORTED_OPTIONS = OPT_TRANSFORMS | OPT_ALL_HANDLES

# Port status bits (TX/BX per-handle status word).
PORT_OCCUPIED = 0x01
PORT_INITIALIZED = 0x10
PORT_ENABLED = 0x20
PORT_OUT_OF_VOLUME = 0x40
PORT_PARTIALLY_OUT_OF_VOLUME = 0x80

ROM_MAX_BYTES = 1024  # a tool definition (SROM image) is at most 1 kB
PVWR_CHUNK = 64  # PVWR writes 64 bytes per command, as 128 hex digits

#: in the emulated tracker's VER reply (its last line): how a client tells it from a real NDI
#: tracker (``tdcr doctor`` refuses the placeholder tool ROM on a real one)
EMULATED_TRACKER_MARK = "tdcr-control emulated tracker, not an NDI product"


def is_emulated_tracker(ver_text: str) -> bool:
    """True when a VER reply comes from this project's emulated tracker, not an NDI one."""
    return EMULATED_TRACKER_MARK in ver_text


# COMM baud-rate codes (first digit of COMM:BDPSH).
BAUD_CODES: dict[str, int] = {
    "0": 9600, "1": 14400, "2": 19200, "3": 38400, "4": 57600, "5": 115200,
    "6": 921600, "7": 1228739, "A": 230400,
}

# Combined API error codes -> short names (reply ``ERRORxx``).
ERROR_NAMES: dict[int, str] = {
    0x01: "invalid command",
    0x02: "command too long",
    0x03: "command too short",
    0x04: "invalid CRC in command",
    0x05: "command execution timed out",
    0x06: "cannot set communication parameters",
    0x07: "wrong number of parameters",
    0x08: "invalid port handle",
    0x09: "invalid tracking priority (S, D or B)",
    0x0A: "invalid LED",
    0x0B: "invalid LED state",
    0x0C: "command invalid in the current mode",
    0x0D: "no tool assigned to the port handle",
    0x0E: "port handle not initialized",
    0x0F: "port handle not enabled",
    0x10: "system not initialized",
    0x11: "cannot stop tracking",
    0x12: "cannot start tracking",
    0x13: "cannot initialize tool",
    0x14: "invalid characterization parameters",
    0x15: "cannot initialize the measurement system",
    0x16: "cannot start diagnostic mode",
    0x17: "cannot stop diagnostic mode",
    0x19: "cannot read firmware version",
    0x1A: "internal measurement system error",
    0x1F: "cannot write SROM data",
    0x23: "parameter out of range",
    0x29: "main processor firmware corrupt",
    0x2A: "no memory available",
    0x2B: "port handle not allocated",
    0x2C: "port handle became unoccupied",
    0x2D: "all port handles allocated",
    0x2E: "invalid port description",
    0x2F: "port already assigned to a port handle",
    0xF1: "too much environmental infrared",
    0xF4: "cannot read flash",
    0xF5: "cannot write flash",
    0xF6: "cannot erase flash",
}


def error_name(code: int) -> str:
    """Name of a Combined API error code (``ERRORxx``), or ``unknown error 0xXX``."""
    return ERROR_NAMES.get(code, f"unknown error 0x{code:02X}")


# ----------------------------------------------------------------------------------------------
# Errors. Everything the parsers raise or return is an NdiProtocolError.


class NdiProtocolError(Exception):
    """A documented protocol failure: bad CRC, bad framing, an ERROR reply or a timeout."""


class NdiCrcError(NdiProtocolError):
    """A reply (or command) whose CRC-16 does not match its contents."""


class NdiFramingError(NdiProtocolError):
    """Bytes that are not a well-formed command or reply."""


class NdiTruncatedReply(NdiFramingError):
    """A reply that stopped before its end (no CR, or fewer bytes than its BX header says)."""


class NdiEncodeError(ValueError):
    """A value that the wire format cannot carry (e.g. a translation beyond +-9999.99 mm)."""


class NdiTimeout(NdiProtocolError):
    """No complete reply within the allowed time."""


class NdiErrorReply(NdiProtocolError):
    """The tracker answered ``ERRORxx``."""

    def __init__(self, code: int, command: str = "") -> None:
        self.code = code
        self.name = error_name(code)
        self.command = command
        where = f" to {command}" if command else ""
        super().__init__(f"NDI ERROR{code:02X}{where}: {self.name}")


# ----------------------------------------------------------------------------------------------
# Commands


@dataclass(frozen=True)
class Command:
    """A decoded command: ``name`` (upper case), ``args`` (text after ':' or ' ')."""

    name: str
    args: str = ""
    had_crc: bool = True


def encode_command(name: str, args: str = "") -> bytes:
    """``NAME:args`` + CRC + CR, ready for the wire."""
    if not name or not all(c.isascii() and (c.isupper() or c.isdigit()) for c in name):
        raise NdiEncodeError(f"command name {name!r} must be upper-case letters and digits")
    if any(not (0x20 <= ord(c) < 0x7F) for c in args):
        raise NdiEncodeError(f"command arguments {args!r} must be printable ASCII")
    text = f"{name}:{args}"
    return (text + crc16_hex(text)).encode("ascii") + CR


def decode_command(line: bytes) -> Command:
    """Decode one command line (without the CR). Raises NdiCrcError or NdiFramingError."""
    try:
        text = bytes(line).decode("ascii")
    except UnicodeDecodeError:
        raise NdiFramingError(f"command has non-ASCII bytes: {bytes(line)[:40]!r}") from None
    i = 0
    while i < len(text) and (text[i].isupper() or text[i].isdigit()):
        i += 1
    name = text[:i]
    if not name:
        raise NdiFramingError(f"command {text[:40]!r} has no name")
    if i == len(text):
        return Command(name, "", had_crc=False)
    if text[i] == " ":
        return Command(name, text[i + 1:], had_crc=False)
    if text[i] != ":":
        raise NdiFramingError(f"command {text[:40]!r}: expected ':' after {name}")
    if len(text) < i + 1 + 4:
        raise NdiFramingError(f"command {text[:40]!r} is too short to carry a CRC")
    body, crc_text = text[:-4], text[-4:]
    if crc16_hex(body) != crc_text.upper():
        raise NdiCrcError(
            f"command CRC mismatch for {body[:40]!r}: got {crc_text}, expected {crc16_hex(body)}")
    return Command(name, body[i + 1:], had_crc=True)


# ----------------------------------------------------------------------------------------------
# ASCII replies


def encode_text_reply(text: str) -> bytes:
    """Text + CRC + CR."""
    return (text + crc16_hex(text)).encode("ascii") + CR


def encode_error_reply(code: int) -> bytes:
    """``ERRORxx`` + CRC + CR."""
    if not 0 <= code <= 0xFF:
        raise NdiEncodeError(f"error code {code} is outside 0..0xFF")
    return encode_text_reply(f"ERROR{code:02X}")


def decode_text_reply(frame: bytes) -> str:
    """Check and strip the CRC and CR of an ASCII reply; return the text. Raises on bad CRC."""
    frame = bytes(frame)
    if frame.endswith(CR):
        frame = frame[:-1]
    if len(frame) < 4:
        raise NdiTruncatedReply(f"reply {frame!r} is too short to carry a CRC")
    body, crc_text = frame[:-4], frame[-4:]
    if not all(chr(c) in _HEX_DIGITS for c in crc_text):
        raise NdiFramingError(f"reply {frame[:40]!r} does not end in 4 hex CRC digits")
    got = int(crc_text, 16)
    if crc16(body) != got:
        raise NdiCrcError(
            f"reply CRC mismatch for {body[:40]!r}: got {got:04X}, computed {crc16(body):04X}")
    return body.decode("ascii")


def parse_error_reply(text: str, command: str = "") -> NdiErrorReply | None:
    """An NdiErrorReply if ``text`` is ``ERRORxx``, else None."""
    if not text.startswith("ERROR"):
        return None
    try:
        code = int(text[5:7], 16)
    except ValueError:
        raise NdiFramingError(f"malformed error reply {text!r}") from None
    return NdiErrorReply(code, command)


# ----------------------------------------------------------------------------------------------
# Tracking data


class HandleStatus(IntEnum):
    """Per-handle status byte of BX (TX spells it as a transform, MISSING or DISABLED)."""

    VALID = 0x01
    MISSING = 0x02
    DISABLED = 0x04


@dataclass(frozen=True)
class HandleState:
    """One port handle in a tracking reply. Position in mm in frame T; error in mm (RMS)."""

    handle: int
    status: HandleStatus
    quaternion: tuple[float, float, float, float] | None = None  # (q0, qx, qy, qz)
    position_mm: tuple[float, float, float] | None = None
    error_mm: float | None = None
    port_status: int = 0
    frame_number: int = 0

    @property
    def missing(self) -> bool:
        """True when the tool gave no transform (hidden, or disabled)."""
        return self.status != HandleStatus.VALID

    @property
    def out_of_volume(self) -> bool:
        """True when the port status flags the tool as outside the measurement volume."""
        return bool(self.port_status & PORT_OUT_OF_VOLUME)

    @property
    def partially_out_of_volume(self) -> bool:
        """True when some markers are outside the measurement volume."""
        return bool(self.port_status & PORT_PARTIALLY_OUT_OF_VOLUME)


@dataclass(frozen=True)
class TrackingReply:
    """A decoded BX or TX reply: the handles in reply order and the system status word."""

    handles: tuple[HandleState, ...]
    system_status: int = 0
    binary: bool = True

    def handle(self, handle: int) -> HandleState | None:
        """The state of port handle ``handle``, or None if the reply does not list it."""
        for h in self.handles:
            if h.handle == handle:
                return h
        return None


def parse_reply_option(args: str) -> int:
    """The reply option of a BX/TX command (4 hex digits; empty means 0x0001)."""
    if args == "":
        return OPT_TRANSFORMS
    if len(args) != 4 or not all(c in _HEX_DIGITS for c in args):
        raise NdiFramingError(f"reply option {args!r} must be 4 hex digits")
    return int(args, 16)


_BX_XFORM = struct.Struct("<8f")
_BX_U32X2 = struct.Struct("<II")


def encode_bx(reply: TrackingReply, option: int = OPT_TRANSFORMS | OPT_ALL_HANDLES) -> bytes:
    """The full BX frame (header, header CRC, body, body CRC) for ``reply``."""
    if not option & OPT_TRANSFORMS:
        raise NdiEncodeError("BX encoder supports reply option 0x0001 (transforms) only")
    if len(reply.handles) > 255:
        raise NdiEncodeError(f"{len(reply.handles)} handles do not fit a BX reply")
    body = bytearray([len(reply.handles)])
    for h in reply.handles:
        body += bytes([h.handle & 0xFF, int(h.status)])
        if h.status == HandleStatus.DISABLED:
            continue
        if h.status == HandleStatus.VALID:
            if h.quaternion is None or h.position_mm is None or h.error_mm is None:
                raise NdiEncodeError(f"valid handle {h.handle:02X} needs a full transform")
            body += _BX_XFORM.pack(*h.quaternion, *h.position_mm, h.error_mm)
        body += _BX_U32X2.pack(h.port_status & 0xFFFFFFFF, h.frame_number & 0xFFFFFFFF)
    body += struct.pack("<H", reply.system_status & 0xFFFF)
    header = struct.pack("<HH", BX_START, len(body))
    return (header + struct.pack("<H", crc16(header)) + bytes(body)
            + struct.pack("<H", crc16(body)))


def decode_bx_body(body: bytes, option: int = OPT_TRANSFORMS | OPT_ALL_HANDLES) -> TrackingReply:
    """Decode a BX body (CRC already checked). Raises NdiFramingError on a malformed body."""
    body = bytes(body)
    if not option & OPT_TRANSFORMS:
        raise NdiFramingError("BX decoder supports reply option 0x0001 (transforms) only")
    if len(body) < 3:
        raise NdiTruncatedReply(f"BX body of {len(body)} bytes is too short")
    count = body[0]
    pos = 1
    handles = []
    for _ in range(count):
        if pos + 2 > len(body):
            raise NdiTruncatedReply("BX body ends inside a handle")
        handle, status_byte = body[pos], body[pos + 1]
        pos += 2
        try:
            status = HandleStatus(status_byte)
        except ValueError:
            raise NdiFramingError(
                f"BX handle {handle:02X} has unknown status 0x{status_byte:02X}") from None
        if status == HandleStatus.DISABLED:
            handles.append(HandleState(handle, status))
            continue
        q = t = err = None
        if status == HandleStatus.VALID:
            if pos + _BX_XFORM.size > len(body):
                raise NdiTruncatedReply("BX body ends inside a transform")
            v = _BX_XFORM.unpack_from(body, pos)
            pos += _BX_XFORM.size
            q, t, err = (v[0], v[1], v[2], v[3]), (v[4], v[5], v[6]), v[7]
        if pos + _BX_U32X2.size > len(body):
            raise NdiTruncatedReply("BX body ends inside a port status / frame number")
        port, frame = _BX_U32X2.unpack_from(body, pos)
        pos += _BX_U32X2.size
        handles.append(HandleState(handle, status, q, t, err, port, frame))
    if pos + 2 != len(body):
        raise NdiFramingError(
            f"BX body length {len(body)} does not match its {count} handles "
            f"({pos + 2} bytes expected)")
    (system_status,) = struct.unpack_from("<H", body, pos)
    return TrackingReply(tuple(handles), system_status, binary=True)


def decode_bx(frame: bytes, option: int = OPT_TRANSFORMS | OPT_ALL_HANDLES) -> TrackingReply:
    """Decode a full BX frame, checking start sequence, length and both CRCs."""
    frame = bytes(frame)
    if len(frame) < 6:
        raise NdiTruncatedReply(f"BX frame of {len(frame)} bytes has no full header")
    start, length, hcrc = struct.unpack_from("<HHH", frame, 0)
    if start != BX_START:
        raise NdiFramingError(f"BX frame starts with 0x{start:04X}, not 0xA5C4")
    if crc16(frame[:4]) != hcrc:
        raise NdiCrcError(f"BX header CRC mismatch: got {hcrc:04X}, computed "
                          f"{crc16(frame[:4]):04X}")
    if len(frame) != 6 + length + 2:
        raise NdiTruncatedReply(
            f"BX frame is {len(frame)} bytes, header says {6 + length + 2}")
    body = frame[6:6 + length]
    (bcrc,) = struct.unpack_from("<H", frame, 6 + length)
    if crc16(body) != bcrc:
        raise NdiCrcError(f"BX body CRC mismatch: got {bcrc:04X}, computed {crc16(body):04X}")
    return decode_bx_body(body, option)


def _fixed(value: float, scale: float, width: int, what: str) -> str:
    if not math.isfinite(value):
        raise NdiEncodeError(f"{what} {value} is not a finite number")
    n = round(value * scale)
    limit = 10 ** (width - 1) - 1
    if abs(n) > limit:
        raise NdiEncodeError(f"{what} {value} is outside what TX can carry "
                             f"(+-{limit / scale})")
    return f"{n:+0{width}d}"


def encode_tx(reply: TrackingReply, option: int = OPT_TRANSFORMS | OPT_ALL_HANDLES) -> str:
    """The TX reply text (CRC not included) for ``reply``. The error saturates at 9.9999 mm."""
    if not option & OPT_TRANSFORMS:
        raise NdiEncodeError("TX encoder supports reply option 0x0001 (transforms) only")
    parts = [f"{len(reply.handles):02X}"]
    for h in reply.handles:
        parts.append(f"{h.handle:02X}")
        if h.status == HandleStatus.DISABLED:
            parts.append("DISABLED\n")
            continue
        if h.status == HandleStatus.VALID:
            if h.quaternion is None or h.position_mm is None or h.error_mm is None:
                raise NdiEncodeError(f"valid handle {h.handle:02X} needs a full transform")
            parts += [_fixed(q, 1e4, 6, "quaternion component") for q in h.quaternion]
            parts += [_fixed(x, 1e2, 7, "translation (mm)") for x in h.position_mm]
            parts.append(_fixed(min(h.error_mm, 9.9999), 1e4, 6, "error (mm)"))  # saturates
        else:
            parts.append("MISSING")
        parts.append(f"{h.port_status & 0xFFFFFFFF:08X}{h.frame_number & 0xFFFFFFFF:08X}\n")
    parts.append(f"{reply.system_status & 0xFFFF:04X}")
    return "".join(parts)


def _hex(text: str, pos: int, n: int, what: str) -> int:
    field = text[pos:pos + n]
    if len(field) != n:
        raise NdiTruncatedReply(f"TX reply ends inside the {what}")
    if not all(c in _HEX_DIGITS for c in field):
        raise NdiFramingError(f"TX {what} {field!r} is not hex")
    return int(field, 16)


def _signed(text: str, pos: int, n: int, scale: float, what: str) -> float:
    field = text[pos:pos + n]
    if len(field) != n:
        raise NdiTruncatedReply(f"TX reply ends inside the {what}")
    if field[0] not in "+-" or not all(c in _DEC_DIGITS for c in field[1:]):
        raise NdiFramingError(f"TX {what} {field!r} is not a signed fixed-width number")
    return int(field) / scale


def decode_tx(text: str, option: int = OPT_TRANSFORMS | OPT_ALL_HANDLES) -> TrackingReply:
    """Decode TX reply text (CRC already stripped). Raises NdiFramingError when malformed."""
    if not option & OPT_TRANSFORMS:
        raise NdiFramingError("TX decoder supports reply option 0x0001 (transforms) only")
    count = _hex(text, 0, 2, "handle count")
    pos = 2
    handles = []
    for _ in range(count):
        handle = _hex(text, pos, 2, "port handle")
        pos += 2
        if text.startswith("DISABLED", pos) or text.startswith("UNOCCUPIED", pos):
            pos += 8 if text[pos] == "D" else 10
            handles.append(HandleState(handle, HandleStatus.DISABLED))
        else:
            q = t = err = None
            if text.startswith("MISSING", pos):
                status = HandleStatus.MISSING
                pos += 7
            else:
                status = HandleStatus.VALID
                qs = [_signed(text, pos + 6 * k, 6, 1e4, "quaternion") for k in range(4)]
                ts = [_signed(text, pos + 24 + 7 * k, 7, 1e2, "translation") for k in range(3)]
                err = _signed(text, pos + 45, 6, 1e4, "error")
                q, t = (qs[0], qs[1], qs[2], qs[3]), (ts[0], ts[1], ts[2])
                pos += 51
            port = _hex(text, pos, 8, "port status")
            frame = _hex(text, pos + 8, 8, "frame number")
            pos += 16
            handles.append(HandleState(handle, status, q, t, err, port, frame))
        end = text.find("\n", pos)  # skip data of reply options we do not decode
        if end < 0:
            raise NdiTruncatedReply(f"TX reply has no line feed after handle {handle:02X}")
        pos = end + 1
    system_status = _hex(text, pos, 4, "system status")
    if pos + 4 != len(text):
        raise NdiFramingError(f"TX reply has {len(text) - pos - 4} unexpected trailing chars")
    return TrackingReply(tuple(handles), system_status, binary=False)


# ----------------------------------------------------------------------------------------------
# Port handles, tool ROMs and communication settings


def format_phsr(entries: list[tuple[int, int]]) -> str:
    """PHSR reply text: count (2 hex), then per handle: handle (2 hex) + port status (3 hex)."""
    return f"{len(entries):02X}" + "".join(f"{h:02X}{s & 0xFFF:03X}" for h, s in entries)


def parse_phsr(text: str) -> list[tuple[int, int]]:
    """Parse PHSR reply text into (handle, port status) pairs."""
    try:
        count = int(text[:2], 16)
        if len(text) < 2 + 5 * count:
            raise NdiTruncatedReply(f"PHSR reply {text!r} is shorter than its {count} handles")
        return [(int(text[2 + 5 * k:4 + 5 * k], 16), int(text[4 + 5 * k:7 + 5 * k], 16))
                for k in range(count)]
    except ValueError:
        raise NdiFramingError(f"malformed PHSR reply {text!r}") from None


def parse_phrq(text: str) -> int:
    """The port handle of a PHRQ reply (2 hex digits)."""
    try:
        if len(text) < 2:
            raise ValueError
        return int(text[:2], 16)
    except ValueError:
        raise NdiFramingError(f"malformed PHRQ reply {text!r}") from None


def format_pvwr_args(handle: int, address: int, chunk: bytes) -> str:
    """PVWR arguments: handle (2 hex), address (4 hex), 64 bytes as 128 hex digits."""
    if len(chunk) > PVWR_CHUNK:
        raise NdiEncodeError(f"PVWR chunk of {len(chunk)} bytes exceeds {PVWR_CHUNK}")
    if address % PVWR_CHUNK or not 0 <= address < ROM_MAX_BYTES:
        raise NdiEncodeError(f"PVWR address {address} must be a multiple of 64 below 1024")
    return f"{handle:02X}{address:04X}" + bytes(chunk).ljust(PVWR_CHUNK, b"\0").hex().upper()


def parse_pvwr_args(args: str) -> tuple[int, int, bytes]:
    """(handle, address, 64 data bytes) from PVWR arguments. Raises NdiFramingError."""
    if len(args) != 6 + 2 * PVWR_CHUNK:
        raise NdiFramingError(f"PVWR arguments are {len(args)} chars, expected "
                              f"{6 + 2 * PVWR_CHUNK}")
    if not all(c in _HEX_DIGITS for c in args):
        raise NdiFramingError("PVWR arguments are not all hex digits")
    return int(args[:2], 16), int(args[2:6], 16), bytes.fromhex(args[6:])


@dataclass(frozen=True)
class CommSettings:
    """Serial settings of a COMM command."""

    baud: int = 9600
    data_bits: int = 8
    parity: str = "N"
    stop_bits: int = 1
    handshake: bool = False


def format_comm_args(settings: CommSettings) -> str:
    """COMM arguments BDPSH for ``settings``."""
    codes = {v: k for k, v in BAUD_CODES.items()}
    if settings.baud not in codes:
        raise NdiEncodeError(f"baud {settings.baud} has no COMM code; use one of "
                             f"{sorted(codes)}")
    parity = {"N": "0", "O": "1", "E": "2"}.get(settings.parity)
    if parity is None or settings.data_bits not in (7, 8) or settings.stop_bits not in (1, 2):
        raise NdiEncodeError(f"unsupported serial settings {settings}")
    return (codes[settings.baud] + ("1" if settings.data_bits == 7 else "0") + parity
            + ("1" if settings.stop_bits == 2 else "0") + ("1" if settings.handshake else "0"))


def parse_comm_args(args: str) -> CommSettings:
    """Decode COMM arguments BDPSH. Raises NdiFramingError on an unknown code."""
    if len(args) != 5:
        raise NdiFramingError(f"COMM arguments {args!r} must be 5 characters (BDPSH)")
    b, d, p, s, h = args.upper()
    if b not in BAUD_CODES or d not in "01" or p not in "012" or s not in "01" or h not in "01":
        raise NdiFramingError(f"COMM arguments {args!r} hold an unknown code")
    return CommSettings(BAUD_CODES[b], 7 if d == "1" else 8, "NOE"[int(p)],
                        2 if s == "1" else 1, h == "1")


# ----------------------------------------------------------------------------------------------
# Reply stream: frames replies out of an arbitrary byte stream and resynchronises after damage.


@dataclass(frozen=True)
class RawReply:
    """One CRC-checked reply: ``text`` (ASCII, CRC stripped) or ``body`` (BX body)."""

    binary: bool
    text: str = ""
    body: bytes = b""
    size: int = 0  # bytes on the wire


def _is_text(c: int) -> bool:
    return 0x20 <= c < 0x7F or c == 0x0A


_RESYNC_WINDOW = 512  # how far back into a damaged ASCII line to look for a glued-on good reply


class ReplyStream:
    """Incremental reply framer.

    ``feed()`` bytes as they arrive; ``next()`` returns a :class:`RawReply`, an
    :class:`NdiProtocolError` describing damaged bytes it skipped (it never raises), or None
    when it needs more bytes. ``discard_partial()`` gives up on an incomplete reply (call it
    when a reply is overdue or before a new command) and rescans what follows it.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._ready: deque[RawReply | NdiProtocolError] = deque()

    def feed(self, data: bytes) -> None:
        """Append received bytes."""
        self._buf += data

    @property
    def pending(self) -> int:
        """Bytes held that do not yet form a complete reply."""
        return len(self._buf)

    def next(self) -> RawReply | NdiProtocolError | None:
        """The next reply or error, or None when more bytes are needed."""
        if self._ready:
            return self._ready.popleft()
        buf = self._buf
        if not buf:
            return None
        if buf[0] == 0xC4:
            return self._next_binary()
        if _is_text(buf[0]):
            return self._next_text()
        n = 1
        while n < len(buf) and buf[n] != 0xC4 and not _is_text(buf[n]):
            n += 1
        del buf[:n]
        return NdiFramingError(f"skipped {n} stray byte(s) between replies")

    def has_reply(self) -> bool:
        """True when :meth:`next` would return a reply or an error now (nothing is consumed)."""
        item = self.next()
        if item is None:
            return False
        self._ready.appendleft(item)
        return True

    def drain(self) -> list[RawReply | NdiProtocolError]:
        """All replies and errors available now."""
        out = []
        while (item := self.next()) is not None:
            out.append(item)
        return out

    def discard_partial(self) -> list[RawReply | NdiProtocolError]:
        """Abandon the incomplete reply at the front; return what rescanning the rest yields."""
        out = self.drain()
        while self._buf:
            out.append(NdiTruncatedReply(
                f"reply abandoned incomplete after {len(self._buf)} byte(s)"))
            del self._buf[:1]
            out += self.drain()
        return out

    def _next_binary(self) -> RawReply | NdiProtocolError | None:
        buf = self._buf
        if len(buf) < 2:
            return None
        if buf[1] != 0xA5:
            del buf[:1]
            return NdiFramingError("stray 0xC4 byte not followed by 0xA5")
        if len(buf) < 6:
            return None
        _start, length, hcrc = struct.unpack_from("<HHH", buf, 0)
        if crc16(buf[:4]) != hcrc:
            del buf[:1]
            return NdiCrcError(f"BX header CRC mismatch: got {hcrc:04X}, computed "
                               f"{crc16(buf[:4]):04X}")
        if length > MAX_REPLY_BYTES:
            del buf[:1]
            return NdiFramingError(f"BX header announces {length} bytes (max {MAX_REPLY_BYTES})")
        total = 6 + length + 2
        if len(buf) < total:
            return None
        body = bytes(buf[6:6 + length])
        (bcrc,) = struct.unpack_from("<H", buf, 6 + length)
        if crc16(body) != bcrc:
            del buf[:6]
            return NdiCrcError(f"BX body CRC mismatch: got {bcrc:04X}, computed "
                               f"{crc16(body):04X}")
        del buf[:total]
        return RawReply(True, body=body, size=total)

    def _next_text(self) -> RawReply | NdiProtocolError | None:
        buf = self._buf
        i = 0
        n = len(buf)
        while i < n and buf[i] != 0x0D:
            if not _is_text(buf[i]):
                del buf[:i]
                return NdiTruncatedReply(f"ASCII reply cut off after {i} byte(s) (no CR)")
            i += 1
        if i == n:
            if n > MAX_REPLY_BYTES:
                del buf[:n]
                return NdiFramingError(f"ASCII reply longer than {MAX_REPLY_BYTES} bytes")
            return None
        line = bytes(buf[:i])
        del buf[:i + 1]
        if len(line) < 4:
            return NdiTruncatedReply(f"reply {line!r} is too short to carry a CRC")
        body, crc_text = line[:-4], line[-4:]
        if not all(chr(c) in _HEX_DIGITS for c in crc_text):
            return NdiFramingError(f"reply {line[:40]!r} does not end in 4 hex CRC digits")
        got = int(crc_text, 16)
        if crc16(body) == got:
            return RawReply(False, text=body.decode("ascii"), size=i + 1)
        # Damage glued in front of a good reply (e.g. a reply that lost its CR): find the
        # shortest tail of the line whose CRC is right.
        for k in range(max(1, len(body) - _RESYNC_WINDOW), len(body)):
            c = body[k]
            if (0x41 <= c <= 0x5A or 0x30 <= c <= 0x39) and crc16(body[k:]) == got:
                self._ready.append(RawReply(False, text=body[k:].decode("ascii"),
                                            size=len(line) - k + 1))
                return NdiTruncatedReply(f"skipped {k} damaged byte(s) before a reply")
        return NdiCrcError(f"reply CRC mismatch for {body[:40]!r}: got {got:04X}, "
                           f"computed {crc16(body):04X}")
