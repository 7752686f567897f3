"""CANopen emergency (EMCY) messages with EPOS4 error code names.

Frame: COB-ID 0x80 + node id, data ``<HB5s>`` = error code, error register (0x1001), five
manufacturer-specific bytes. Code 0x0000 means "error reset / no error".
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

__all__ = [
    "EMCY_CODES",
    "EmcyFrameError",
    "EmcyMessage",
    "emcy_name",
    "pack_emcy",
    "parse_emcy",
]

_EMCY = struct.Struct("<HB5s")

#: EPOS4 error codes (firmware specification, "Error code definition").
EMCY_CODES: dict[int, str] = {
    0x0000: "no error",
    0x1000: "generic error",
    0x1080: "generic initialization error",
    0x1090: "firmware incompatibility error",
    0x2310: "overcurrent error",
    0x2320: "power stage protection error",
    0x3210: "overvoltage error",
    0x3220: "undervoltage error",
    0x4210: "thermal overload error",
    0x5113: "logic supply voltage too low error",
    0x5280: "hardware defect error",
    0x5281: "hardware incompatibility error",
    0x6080: "sign of life error",
    0x6320: "software parameter error",
    0x7320: "position sensor error",
    0x7380: "position sensor breach error",
    0x7381: "position sensor resolution error",
    0x7382: "position sensor index error",
    0x7388: "hall sensor error",
    0x8110: "CAN overrun error (object lost)",
    0x8111: "CAN overrun error",
    0x8120: "CAN passive mode error",
    0x8130: "CAN heartbeat error",
    0x8150: "CAN PDO COB-ID collision",
    0x81FD: "CAN bus turned off",
    0x81FE: "CAN Rx queue overflow",
    0x81FF: "CAN Tx queue overflow",
    0x8210: "CAN PDO length error",
    0x8250: "RPDO timeout",
    0x8611: "following error",
    0x8A80: "negative limit switch error",
    0x8A81: "positive limit switch error",
    0x8A82: "software position limit error",
    0x8A88: "STO error",
    0xFF01: "system overloaded error",
    0xFF02: "watchdog error",
    0xFF0B: "system peak overloaded error",
    0xFF10: "controller gain error",
}

# CiA 301 error-code classes (high byte), for codes the table above does not name.
_CLASSES: dict[int, str] = {
    0x00: "error reset", 0x10: "generic error", 0x20: "current", 0x30: "voltage",
    0x40: "temperature", 0x50: "device hardware", 0x60: "device software",
    0x70: "additional modules", 0x80: "monitoring", 0x90: "external error",
    0xF0: "additional functions", 0xFF: "device specific",
}


class EmcyFrameError(ValueError):
    """A frame on an EMCY COB-ID is not a valid EMCY message (wrong length)."""


@dataclass(frozen=True)
class EmcyMessage:
    """One parsed EMCY: ``code``, ``register`` (0x1001 value), manufacturer ``data``."""

    node_id: int
    code: int
    register: int
    data: bytes

    @property
    def name(self) -> str:
        """Human name of the code (EPOS4 table, else its CiA 301 class)."""
        return emcy_name(self.code)

    @property
    def is_reset(self) -> bool:
        """True for code 0x0000: the node left its error state."""
        return self.code == 0

    def __str__(self) -> str:
        return (f"node {self.node_id}: EMCY 0x{self.code:04X} {self.name} "
                f"(reg 0x{self.register:02X})")


def emcy_name(code: int) -> str:
    """Name of an EMCY error code; unknown codes are named by their CiA 301 class."""
    if code in EMCY_CODES:
        return EMCY_CODES[code]
    cls = _CLASSES.get(code >> 8 & 0xFF) or _CLASSES.get(code >> 8 & 0xF0)
    return f"unknown {cls or 'error'} 0x{code:04X}"


def parse_emcy(node_id: int, data: bytes | bytearray | memoryview) -> EmcyMessage:
    """Parse EMCY data (8 bytes; CiA 301 allows a shorter frame only for nothing)."""
    if len(data) != 8:
        raise EmcyFrameError(f"node {node_id}: EMCY frame has {len(data)} bytes, expected 8")
    code, register, manu = _EMCY.unpack(bytes(data))
    return EmcyMessage(node_id, code, register, manu)


def pack_emcy(code: int, register: int, data: bytes = b"") -> bytes:
    """EMCY data bytes for ``code`` (uint16) and ``register`` (uint8), data padded to 5."""
    if not 0 <= code <= 0xFFFF or not 0 <= register <= 0xFF or len(data) > 5:
        raise ValueError(f"EMCY code 0x{code:X} / register 0x{register:X} / {len(data)} "
                         "manufacturer bytes out of range")
    return _EMCY.pack(code, register, data.ljust(5, b"\0"))
