"""Unit conversion between the project's units (mm, mm/s, mm/s^2) and the EPOS4's.

The drive works in encoder counts (position), motor rpm (velocity) and rpm/s (acceleration).
Module position p in mm, + = tendon pulled in; counts = round(p * counts_per_mm).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["DriveUnits"]

INT32_MIN, INT32_MAX = -(1 << 31), (1 << 31) - 1


@dataclass(frozen=True)
class DriveUnits:
    """Conversions for one linear module: ``counts_per_turn`` motor encoder counts per motor
    turn and ``counts_per_mm`` counts per mm of module travel."""

    counts_per_mm: float
    counts_per_turn: int

    @classmethod
    def from_drives(cls, drives: object) -> DriveUnits:
        """From a rig's ``DrivesConfig``."""
        return cls(float(drives.counts_per_mm),  # type: ignore[attr-defined]
                   int(drives.encoder_counts_per_turn))  # type: ignore[attr-defined]

    def mm_to_counts(self, mm: float) -> int:
        """Module position in mm -> encoder counts (int32; out of range raises ValueError)."""
        counts = round(mm * self.counts_per_mm)
        if not INT32_MIN <= counts <= INT32_MAX:
            raise ValueError(f"position {mm!r} mm = {counts} counts is outside int32")
        return counts

    def counts_to_mm(self, counts: int) -> float:
        """Encoder counts -> module position in mm."""
        return counts / self.counts_per_mm

    def mm_s_to_rpm(self, mm_s: float) -> int:
        """Module speed in mm/s -> motor speed in rpm (rounded up, at least 1)."""
        return max(1, int(-(-mm_s * self.counts_per_mm * 60.0 // self.counts_per_turn)))

    def mm_s2_to_rpm_s(self, mm_s2: float) -> int:
        """Module acceleration in mm/s^2 -> motor acceleration in rpm/s (at least 1)."""
        return self.mm_s_to_rpm(mm_s2)
