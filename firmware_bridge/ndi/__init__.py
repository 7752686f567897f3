"""NDI Polaris over the Combined API: CRC, the shared codec (:mod:`.protocol`), the client.

The emulated tracker in :mod:`simulator.ndi_emulator` uses the same codec, so the protocol is
written once. See docs/ndi.md.
"""

from firmware_bridge.ndi.crc import crc16, crc16_hex
from firmware_bridge.ndi.protocol import (
    HandleState,
    HandleStatus,
    NdiCrcError,
    NdiErrorReply,
    NdiFramingError,
    NdiProtocolError,
    NdiTimeout,
    NdiTruncatedReply,
    TrackingReply,
)

__all__ = [
    "PLACEHOLDER_ROM_MAGIC",
    "HandleState",
    "HandleStatus",
    "NdiCrcError",
    "NdiErrorReply",
    "NdiFramingError",
    "NdiProtocolError",
    "NdiTimeout",
    "NdiTruncatedReply",
    "TrackingReply",
    "crc16",
    "crc16_hex",
    "default_rom_path",
    "is_placeholder_rom",
]

#: how the shipped placeholder tool ROM begins (roms/README.md); no NDI tracker can track it
PLACEHOLDER_ROM_MAGIC = b"TDCR PLACEHOLDER TOOL ROM"


def default_rom_path() -> str:
    """Path of the shipped placeholder tool ROM (see firmware_bridge/ndi/roms/README.md)."""
    from pathlib import Path

    return str(Path(__file__).with_name("roms") / "tdcr_tip_marker.rom")


def is_placeholder_rom(data: bytes) -> bool:
    """True for the shipped placeholder tool ROM (or a copy of it): the emulated tracker takes
    it, a real NDI tracker needs the tool's own ROM file."""
    return data.startswith(PLACEHOLDER_ROM_MAGIC)
