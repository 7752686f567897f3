"""CAN 2.0A frame lengths and the bus load of the EPOS4 cyclic exchange.

A base-format data frame has 47 fixed bits plus 8 per data byte; bit stuffing (a complement
bit after five equal bits) applies from SOF to the end of the CRC, i.e. over 34 + 8n bits, and
adds at most (34 + 8n - 1) // 4 bits. :func:`frame_bits` gives that worst case, or the exact
count for given identifier and data (CRC-15 computed, stuffing counted bit by bit).
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["cycle_bits", "frame_bits", "load_percent", "max_whole_ms_rate_hz"]

_CRC15_POLY = 0x4599


def _crc15(bits: Sequence[int]) -> int:
    crc = 0
    for b in bits:
        nxt = b ^ (crc >> 14 & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= _CRC15_POLY
    return crc


def _bits(value: int, width: int) -> list[int]:
    return [value >> (width - 1 - i) & 1 for i in range(width)]


def frame_bits(n_bytes: int, cob_id: int | None = None, data: bytes | None = None) -> int:
    """Bits on the wire (with 3-bit interframe space) of one base-format data frame.

    Without ``cob_id``/``data``: the worst case for ``n_bytes`` data bytes. With them: the
    exact length of that frame.
    """
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"a classic CAN frame carries 0..8 data bytes, not {n_bytes}")
    fixed_tail = 3 + 7 + 3  # CRC delimiter, ACK slot + delimiter; EOF; interframe space
    if cob_id is None or data is None:
        stuffed = 34 + 8 * n_bytes
        return stuffed + (stuffed - 1) // 4 + fixed_tail
    if len(data) != n_bytes or not 0 <= cob_id <= 0x7FF:
        raise ValueError("data length must equal n_bytes and cob_id must be 11-bit")
    head = [0, *_bits(cob_id, 11), 0, 0, 0, *_bits(n_bytes, 4)]
    for byte in data:
        head += _bits(byte, 8)
    head += _bits(_crc15(head), 15)
    stuff, run, last = 0, 0, None
    for b in head:
        if b == last:
            run += 1
        else:
            run, last = 1, b
        if run == 5:
            stuff += 1
            last, run = 1 - b, 1  # the stuff bit starts a new run
    return len(head) + stuff + fixed_tail


def cycle_bits(drives: int, cycle_ms: float, heartbeat_ms: float, current_every: int) -> float:
    """Worst-case bits per cycle: SYNC, per drive RPDO1 (6 B) and TPDO1 (6 B), TPDO2 (4 B)
    every ``current_every`` cycles, and the heartbeats of the drives and the master."""
    hb_per_cycle = cycle_ms / heartbeat_ms * (drives + 1)
    return (frame_bits(0) + drives * (2 * frame_bits(6) + frame_bits(4) / current_every)
            + hb_per_cycle * frame_bits(1))


def load_percent(bits_per_cycle: float, cycle_ms: float, bitrate: int = 1_000_000) -> float:
    """Bus load in percent of ``bitrate`` for ``bits_per_cycle`` every ``cycle_ms``."""
    return 100.0 * bits_per_cycle / (bitrate * cycle_ms / 1000.0)


def max_whole_ms_rate_hz(drives: int, heartbeat_ms: float, current_every: int,
                         limit_percent: float = 60.0, bitrate: int = 1_000_000) -> float:
    """Highest rate 1000/k Hz (k whole ms, as the EPOS4 interpolation period needs) whose
    worst-case load stays under ``limit_percent``."""
    for k in range(1, 256):
        if load_percent(cycle_bits(drives, k, heartbeat_ms, current_every), k, bitrate) < \
                limit_percent:
            return 1000.0 / k
    return 0.0
