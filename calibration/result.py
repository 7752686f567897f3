"""What ``tdcr run`` needs from a calibration: the tendons' zero and the tracker registration.

``calibration.json`` holds the zeroing and registration results (their ``to_dict`` forms), the
rig's geometry they were made for and a checksum over the rest, written atomically.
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

__all__ = ["CalibrationError", "CalibrationResult"]

FORMAT = "tdcr-calibration/1"
GEOMETRY_KEYS = ("length_mm", "tendon_radius_mm", "disk_count", "disk_spacing_mm")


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


@dataclass
class CalibrationResult:
    """Tendon zero (module positions of the straight pose, mm) and registration T -> B."""

    zeroing: ZeroingResult
    registration: Registration
    geometry: dict[str, float]

    @property
    def zero_mm(self) -> np.ndarray:
        return np.asarray(self.zeroing.zero_mm, dtype=float)

    @classmethod
    def of(cls, rig: RigConfig, zeroing: ZeroingResult,
           registration: Registration) -> CalibrationResult:
        return cls(zeroing, registration, rig_geometry(rig))

    def to_dict(self) -> dict[str, Any]:
        body = {"format": FORMAT, "geometry": self.geometry, "zeroing": self.zeroing.to_dict(),
                "registration": self.registration.to_dict()}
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
        return cls(ZeroingResult.from_dict(data["zeroing"]),
                   Registration.from_dict(data["registration"]), geometry)

