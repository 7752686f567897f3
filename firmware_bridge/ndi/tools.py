"""The tools the controller tracks, and how their port handles are bound to their ROMs.

Two tools at most: the **tip** marker (``[tracker] tool_rom``) and, optionally, a **reference**
marker fixed to the robot's base (``[tracker] reference_rom``: the usual NDI practice, so that a
bumped or moved camera does not move the robot's frame). Each ROM is uploaded on a port handle
of its own (PHRQ gives it); :class:`ToolHandles` keeps which handle is which, and a tracking
reply is always read by those handles (``TrackingReply.handle(h)``), never by the order of its
handles: a tracker lists every enabled port (a wired tool, a pointer, a second marker) in an
order of its own.

ROM settings: ``tool_rom`` empty is the shipped placeholder tip ROM; ``reference_rom`` empty is
no reference marker, :data:`PLACEHOLDER_KEYWORD` (``"placeholder"``) the shipped placeholder
reference ROM (``roms/tdcr_base_reference.rom``, which the emulated tracker reports as the tool
fixed to the robot's base), anything else the path of the lab's reference ROM file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "PLACEHOLDER_KEYWORD",
    "REFERENCE_ROM_NAME",
    "ToolHandles",
    "default_reference_rom_path",
    "reference_rom_source",
]

#: ``[tracker] reference_rom`` = this: the shipped placeholder reference ROM
PLACEHOLDER_KEYWORD = "placeholder"
#: how the placeholder reference ROM begins (its 32-byte name field, roms/README.md): the
#: emulated tracker reports the base reference tool on a port whose ROM begins so
REFERENCE_ROM_NAME = b"TDCR PLACEHOLDER TOOL ROM v1 REF"


@dataclass(frozen=True)
class ToolHandles:
    """Port handles of the tracked tools, as PHRQ gave them when each ROM was loaded.

    ``tip``: the tip marker's handle. ``reference``: the base reference marker's, or None when
    no reference is configured (then the tip is measured in the tracker frame T; with one, in
    the reference frame R, the frame of the tool fixed to the robot's base).
    """

    tip: int
    reference: int | None = None

    def __post_init__(self) -> None:
        if self.reference is not None and self.reference == self.tip:
            raise ValueError(f"the tip and the reference tool share port handle "
                             f"{self.tip:#04x}: each ROM needs its own handle")

    @property
    def frame(self) -> str:
        """The frame the tip is measured in: ``"reference"`` with a reference, else
        ``"tracker"`` (what a calibration's registration maps from)."""
        return "tracker" if self.reference is None else "reference"


def default_reference_rom_path() -> str:
    """Path of the shipped placeholder reference ROM (see roms/README.md)."""
    return str(Path(__file__).with_name("roms") / "tdcr_base_reference.rom")


def reference_rom_source(setting: str) -> str | None:
    """The reference ROM file of a ``[tracker] reference_rom`` setting: None for "" (no
    reference marker), the placeholder for :data:`PLACEHOLDER_KEYWORD`, else the path."""
    setting = setting.strip()
    if not setting:
        return None
    if setting == PLACEHOLDER_KEYWORD:
        return default_reference_rom_path()
    return setting
