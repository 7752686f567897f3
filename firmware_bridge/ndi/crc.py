"""CRC-16/ARC as used by the NDI Combined API.

Polynomial 0x8005 processed bit-reflected (0xA001), initial value 0, no final XOR. Commands and
ASCII replies carry it as four upper-case hex digits before the CR; BX binary replies carry it as
a little-endian 16-bit word after the header and after the body. Because the CRC is linear with
init 0, running it over ``data + crc.to_bytes(2, "little")`` gives 0.
"""

from __future__ import annotations

__all__ = ["crc16", "crc16_hex"]


def _make_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_TABLE = _make_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0) -> int:
    """CRC-16/ARC of ``data``, continuing from ``crc`` (0 to start). Returns 0..0xFFFF."""
    table = _TABLE
    for byte in bytes(data):
        crc = (crc >> 8) ^ table[(crc ^ byte) & 0xFF]
    return crc


def crc16_hex(data: bytes | bytearray | str) -> str:
    """The CRC of ``data`` as the four upper-case hex digits NDI puts on the wire."""
    if isinstance(data, str):
        data = data.encode("ascii")
    return f"{crc16(data):04X}"
