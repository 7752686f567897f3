"""OpenIGTLink messages the server sends and accepts, built and read with pyigtl.

pyigtl (``pyigtl.messages``) is the only encoder and decoder of the protocol here: packing
(``MessageBase.pack``, which computes the body's CRC-64) and unpacking
(``MessageBase.parse_header``, ``create_message``, ``unpack``). This module adds what a server
facing unknown peers needs around it and pyigtl does not do: it checks the header's CRC field
against the body (pyigtl never does), caps the body size before any body byte is buffered, and
turns pyigtl's assorted exceptions on garbage into one :class:`BadMessage` with a readable
reason.

Device names (at most 20 bytes on the wire): the server sends TRANSFORM ``TipToBase``,
``TipToTracker``, ``TargetToBase`` and STRING ``Mode``, ``Status``, ``Refused``; it accepts a
target as TRANSFORM or POINT ``Target``.
"""

from __future__ import annotations

import math

import numpy as np
from pyigtl.messages import CRC64, MessageBase, PointMessage, StringMessage, TransformMessage

__all__ = [
    "HEADER_SIZE",
    "MAX_BODY_BYTES",
    "MAX_STRING_CHARS",
    "MODE",
    "REFUSED",
    "STATUS",
    "TARGET",
    "TARGET_TO_BASE",
    "TIP_TO_BASE",
    "TIP_TO_TRACKER",
    "BadMessage",
    "RejectedTarget",
    "next_message",
    "pack_string",
    "pack_transform",
    "target_position",
]

#: device names the server sends
TIP_TO_BASE = "TipToBase"
TIP_TO_TRACKER = "TipToTracker"
TARGET_TO_BASE = "TargetToBase"
MODE = "Mode"
STATUS = "Status"
REFUSED = "Refused"
#: the device name of a commanded target (TRANSFORM or POINT)
TARGET = "Target"
#: STRING from the commander: "stop" ends a streamed run (ramp to straight, run complete)
COMMAND = "Command"
STOP_COMMAND = "stop"

HEADER_SIZE = MessageBase.IGTL_HEADER_SIZE  # 58 bytes
#: default cap on one message's body (bytes): a target is 48 (TRANSFORM) or 136 (POINT)
MAX_BODY_BYTES = 1 << 20
#: a STRING is cut to this many characters (the wire length field is 16 bits)
MAX_STRING_CHARS = 4096
#: header versions the protocol defines (1: OpenIGTLink 1 and 2; 2: OpenIGTLink 3)
_HEADER_VERSIONS = (1, 2)
#: the largest timestamp the header's 32-bit seconds field holds
_MAX_TIMESTAMP_S = float(2**32 - 1)


class BadMessage(Exception):
    """Bytes from a peer that are not a well-formed OpenIGTLink message (the reason is the
    text): the connection cannot be trusted any more and is closed."""


class RejectedTarget(Exception):
    """A well-formed Target message whose position cannot be used (non-finite numbers, no
    points); the connection stays open."""


def _wire_timestamp(t_s: float) -> float:
    """``t_s`` as the header's unsigned 32.32 fixed-point field can hold it (pyigtl's pack
    raises on a negative or non-finite one): clamped to [0, 2**32 - 1], NaN -> 0."""
    if not t_s >= 0.0:  # also NaN
        return 0.0
    return min(float(t_s), _MAX_TIMESTAMP_S)


def pack_transform(device_name: str, matrix: np.ndarray, t_s: float) -> bytes:
    """A TRANSFORM message: ``matrix`` a 4x4 homogeneous transform (translation in mm; sent
    as float32), timestamp ``t_s`` in seconds."""
    return TransformMessage(matrix, timestamp=_wire_timestamp(t_s),
                            device_name=device_name).pack()


def pack_string(device_name: str, text: str, t_s: float) -> bytes:
    """A STRING message, timestamp ``t_s`` in seconds. The text goes out as ASCII (other
    characters become ``?``: pyigtl 0.3.4's encoder raises on non-ASCII text) and is cut to
    :data:`MAX_STRING_CHARS`."""
    ascii_text = text[:MAX_STRING_CHARS].encode("ascii", "replace").decode("ascii")
    return StringMessage(ascii_text, timestamp=_wire_timestamp(t_s),
                         device_name=device_name).pack()


def next_message(buf: bytearray, max_body: int = MAX_BODY_BYTES) -> tuple[dict, bytes] | None:
    """Take the first complete message off the front of ``buf`` (a peer's received bytes):
    (pyigtl's header fields, body), or None while it is incomplete (``buf`` untouched).

    Raises :class:`BadMessage` on a malformed header, a body over ``max_body`` bytes (as soon
    as the header is in: the body is never buffered) or a CRC that does not match the body."""
    if len(buf) < HEADER_SIZE:
        return None
    header = bytes(buf[:HEADER_SIZE])
    try:
        fields = MessageBase.parse_header(header)
    except (UnicodeDecodeError, ValueError) as exc:
        raise BadMessage(f"malformed header ({type(exc).__name__}: not OpenIGTLink?)") from exc
    version = fields["header_version"]
    if version not in _HEADER_VERSIONS:
        raise BadMessage(f"malformed header (header version {version}: not OpenIGTLink?)")
    mtype = fields["message_type"]
    if not mtype or not (mtype.isascii() and mtype.isprintable()):
        raise BadMessage(f"malformed header (message type {mtype!r})")
    size = fields["body_size"]
    if size > max_body:
        raise BadMessage(f"{mtype} body of {size} bytes is over the cap of {max_body} bytes")
    end = HEADER_SIZE + size
    if len(buf) < end:
        return None
    body = bytes(buf[HEADER_SIZE:end])
    del buf[:end]
    # pyigtl's parse_header drops the CRC field (the header's last 8 bytes, big-endian u64)
    # and pyigtl never checks it: compare it with pyigtl's own CRC-64 of the body
    crc = int.from_bytes(header[-8:], "big")
    if crc != CRC64(body):
        raise BadMessage(f"bad CRC in {mtype} {fields['device_name']!r}")
    return fields, body


def target_position(fields: dict, body: bytes) -> tuple[float, float, float]:
    """(x, y, z) in mm of a Target message (``fields["device_name"] == TARGET``): a TRANSFORM's
    translation column, or a POINT's first point.

    Raises :class:`BadMessage` when pyigtl cannot unpack the body, :class:`RejectedTarget`
    when the numbers cannot be a target, ValueError for another message type."""
    mtype = fields["message_type"]
    if mtype not in ("TRANSFORM", "POINT"):
        raise ValueError(f"a {mtype} message is no target")
    msg = MessageBase.create_message(mtype)
    try:
        msg.unpack(fields, body)
    except Exception as exc:  # pyigtl raises struct.error, IndexError, TypeError, ... on garbage
        raise BadMessage(f"{mtype} {TARGET!r} does not unpack "
                         f"({type(exc).__name__}: {exc})") from exc
    if isinstance(msg, TransformMessage):
        values = [float(v) for v in np.asarray(msg.matrix)[:3, :].ravel()]
        xyz = values[3], values[7], values[11]
    else:
        assert isinstance(msg, PointMessage)
        if not msg.positions:
            raise RejectedTarget(f"POINT {TARGET!r} has no points")
        x, y, z = (float(v) for v in msg.positions[0])
        values = [x, y, z]
        xyz = x, y, z
    if not all(math.isfinite(v) for v in values):
        raise RejectedTarget(f"{mtype} {TARGET!r} has non-finite numbers")
    return xyz


def string_text(fields: dict, body: bytes) -> str:
    """The text of a STRING message. Raises :class:`BadMessage` when pyigtl cannot unpack
    it, ValueError for another message type."""
    if fields["message_type"] != "STRING":
        raise ValueError(f"a {fields['message_type']} message is no STRING")
    msg = MessageBase.create_message("STRING")
    try:
        msg.unpack(fields, body)
    except Exception as exc:  # as target_position: pyigtl raises many kinds on garbage
        raise BadMessage(f"STRING {fields['device_name']!r} does not unpack "
                         f"({type(exc).__name__}: {exc})") from exc
    return str(msg.string)
