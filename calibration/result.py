"""What ``tdcr run`` needs from a calibration: the tendons' zero and the tracker registration.

``calibration.json`` holds the zeroing and registration results (their ``to_dict`` forms), the
rig's geometry they were made for, ``registration_frame`` (the frame the registration maps to
the base: ``"tracker"``, the tracker frame T, or ``"reference"``, the frame of a reference tool
fixed to the robot's base, ``[tracker] reference_rom``; a file without it is ``"tracker"``) and
a checksum over the rest, written atomically. A run whose rig measures the tip in the other
frame is refused (:meth:`CalibrationResult.check_frame`).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calibration.registration import Registration
from calibration.zeroing import ZeroingResult
from controller.records.atomic_io import atomic_write_json
from controller.rig_config import RigConfig
from firmware_bridge.ndi.tools import reference_rom_source

__all__ = ["FRAMES", "CalibrationError", "CalibrationResult", "rig_frame"]

FORMAT = "tdcr-calibration/1"
GEOMETRY_KEYS = ("length_mm", "tendon_radius_mm", "disk_count", "disk_spacing_mm")
#: the frames a registration maps from: the tracker's, or a reference tool's on the base
FRAMES = ("tracker", "reference")


class CalibrationError(ValueError):
    """A calibration file is missing, corrupt, tampered with or for another rig."""


def json_digest(body: dict[str, Any]) -> str:
    """sha256 of a JSON body with sorted keys (the self-checksum of calibration files)."""
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def rig_geometry(rig: RigConfig) -> dict[str, float]:
    """The robot geometry a calibration is bound to (``robot.*`` keys, mm / count)."""
    return {k: float(getattr(rig.robot, k)) for k in GEOMETRY_KEYS}


def geometry_mismatch(geometry: dict[str, Any], rig: RigConfig) -> str | None:
    """``made for robot.KEY = X, the rig has Y`` for the first key that differs, else None."""
    have = rig_geometry(rig)
    for key in GEOMETRY_KEYS:
        want = float(geometry.get(key, float("nan")))
        if not abs(want - have[key]) <= 1e-9 * max(1.0, abs(have[key])):
            return f"made for robot.{key} = {want:g}, the rig has {have[key]:g}"
    return None


def rig_frame(rig: RigConfig) -> str:
    """The frame ``rig`` measures the tip in: ``"reference"`` with ``[tracker] reference_rom``,
    else ``"tracker"``."""
    return "tracker" if reference_rom_source(rig.tracker.reference_rom) is None else "reference"


@dataclass
class CalibrationResult:
    """Tendon zero (module positions of the straight pose, mm) and registration M -> B, M the
    ``frame`` the tip was measured in (:data:`FRAMES`: the tracker's T, or the reference
    tool's R)."""

    zeroing: ZeroingResult
    registration: Registration
    geometry: dict[str, float]
    frame: str = "tracker"

    @property
    def zero_mm(self) -> np.ndarray:
        return np.asarray(self.zeroing.zero_mm, dtype=float)

    @classmethod
    def of(cls, rig: RigConfig, zeroing: ZeroingResult,
           registration: Registration) -> CalibrationResult:
        return cls(zeroing, registration, rig_geometry(rig), rig_frame(rig))

    def check_frame(self, rig: RigConfig, where: str = "the calibration") -> None:
        """CalibrationError when ``rig`` measures the tip in another frame than this
        registration maps from (a reference tool added to or taken off the rig file since)."""
        have = rig_frame(rig)
        if have == self.frame:
            return
        if self.frame == "reference":
            why = ("was made with a reference tool on the robot's base (its registration maps "
                   "the reference tool's frame), the rig file has none ([tracker] "
                   "reference_rom is empty)")
        else:
            why = ("was made without a reference tool (its registration maps the tracker "
                   f"frame), the rig file has one ([tracker] reference_rom = "
                   f"{rig.tracker.reference_rom!r})")
        raise CalibrationError(f"{where} {why}: calibrate again with this rig file, or use "
                               "the rig file it was made with")

    def to_dict(self) -> dict[str, Any]:
        body = {"format": FORMAT, "geometry": self.geometry, "zeroing": self.zeroing.to_dict(),
                "registration": self.registration.to_dict(), "registration_frame": self.frame}
        return {**body, "sha256": json_digest(body)}

    def save(self, path: str | Path) -> None:
        """Write atomically (temporary file, fsync, rename)."""
        atomic_write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path, rig: RigConfig) -> CalibrationResult:
        """Read and check a calibration file against ``rig``'s geometry and its checksum."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise CalibrationError(f"calibration file {path} does not exist") from None
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise CalibrationError(f"calibration file {path} is unreadable: {exc}") from None
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise CalibrationError(f"{path}: not a {FORMAT} file")
        want = data.pop("sha256", None)
        if want != json_digest(data):
            raise CalibrationError(f"{path}: checksum mismatch: the file was changed or is "
                                   "damaged; calibrate again")
        geometry = data["geometry"]
        mismatch = geometry_mismatch(geometry, rig)
        if mismatch:
            raise CalibrationError(f"{path}: {mismatch}; calibrate this rig")
        frame = data.get("registration_frame", "tracker")
        if frame not in FRAMES:
            raise CalibrationError(f"{path}: registration_frame {frame!r} is not one of "
                                   f"{', '.join(FRAMES)}")
        return cls(ZeroingResult.from_dict(data["zeroing"]),
                   Registration.from_dict(data["registration"]), geometry, frame)

