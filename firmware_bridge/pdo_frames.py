"""Prebuilt PDO frames for the cyclic phase and the parsers of what comes back.

Mapping used by this project (written by the driver in pre-operational):

* RPDO1 (0x200 + id, synchronous): controlword 0x6040 (u16), target position 0x607A (i32);
* TPDO1 (0x180 + id, every SYNC): statusword 0x6041 (u16), position actual 0x6064 (i32);
* TPDO2 (0x280 + id, every ``CURRENT_EVERY_N_SYNC``-th SYNC): current actual averaged
  0x30D1:01 (i32, mA).

Per tick the loop packs new values into the preallocated ``can.Message`` objects in place
(``struct.pack_into``): no allocation on the hot path.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

import can

__all__ = [
    "CURRENT_EVERY_N_SYNC",
    "KIND_EMCY",
    "KIND_HEARTBEAT",
    "KIND_SDO",
    "KIND_TPDO1",
    "KIND_TPDO2",
    "RPDO1_MAP",
    "TPDO1_MAP",
    "TPDO2_MAP",
    "FrameRouter",
    "PdoFrameError",
    "RpdoFrames",
    "parse_tpdo1",
    "parse_tpdo2",
]

RPDO1_MAP = (0x60400010, 0x607A0020)
TPDO1_MAP = (0x60410010, 0x60640020)
TPDO2_MAP = (0x30D10120,)
CURRENT_EVERY_N_SYNC = 10  #: TPDO2 transmission type: current is slow, keep the bus free

SYNC_COB_ID = 0x080
_RPDO1 = struct.Struct("<Hi")
_TPDO1 = struct.Struct("<Hi")
_TPDO2 = struct.Struct("<i")

KIND_TPDO1, KIND_TPDO2, KIND_EMCY, KIND_HEARTBEAT, KIND_SDO = 1, 2, 3, 4, 5


class PdoFrameError(ValueError):
    """A frame on a PDO COB-ID has the wrong length for the mapping."""


class RpdoFrames:
    """RPDO1 of each drive plus SYNC and the master heartbeat, built once, packed in place."""

    def __init__(self, node_ids: Sequence[int], master_node_id: int) -> None:
        self.rpdo = [can.Message(arbitration_id=0x200 + n, is_extended_id=False,
                                 data=bytearray(_RPDO1.size)) for n in node_ids]
        self.sync = can.Message(arbitration_id=SYNC_COB_ID, is_extended_id=False, data=b"")
        # NMT state of the master in its heartbeat: 0x05 operational.
        self.heartbeat = can.Message(arbitration_id=0x700 + master_node_id,
                                     is_extended_id=False, data=bytearray([0x05]))

    def pack(self, i: int, controlword: int, target_counts: int) -> None:
        """Put controlword (u16) and target position (i32 counts) into drive i's RPDO1."""
        _RPDO1.pack_into(self.rpdo[i].data, 0, controlword, target_counts)


def parse_tpdo1(data: bytes | bytearray) -> tuple[int, int]:
    """TPDO1 -> (statusword, position actual in counts)."""
    if len(data) != _TPDO1.size:
        raise PdoFrameError(f"TPDO1 has {len(data)} bytes, mapping needs {_TPDO1.size}")
    return _TPDO1.unpack(data)


def parse_tpdo2(data: bytes | bytearray) -> int:
    """TPDO2 -> current actual averaged in mA."""
    if len(data) != _TPDO2.size:
        raise PdoFrameError(f"TPDO2 has {len(data)} bytes, mapping needs {_TPDO2.size}")
    return _TPDO2.unpack(data)[0]


class FrameRouter:
    """COB-ID -> (kind, drive index) for the frames the driver listens to."""

    def __init__(self, node_ids: Sequence[int]) -> None:
        self.table: dict[int, tuple[int, int]] = {}
        for i, n in enumerate(node_ids):
            self.table[0x180 + n] = (KIND_TPDO1, i)
            self.table[0x280 + n] = (KIND_TPDO2, i)
            self.table[0x080 + n] = (KIND_EMCY, i)
            self.table[0x700 + n] = (KIND_HEARTBEAT, i)
            self.table[0x580 + n] = (KIND_SDO, i)

    def route(self, cob_id: int) -> tuple[int, int] | None:
        """(kind, drive index) of a COB-ID, or None for a frame not for us."""
        return self.table.get(cob_id)
