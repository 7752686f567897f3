"""Optical tracker model: what an NDI Polaris would report of the tip marker.

The marker sits at a fixed offset from the tip (``marker_offset_mm`` in the tip frame, marker axes
= tip axes). The tracker frame T is at a rigid transform from the robot base B that the
controller never sees (``base_in_tracker_*``, hidden): p_T = R_TB p_B + t_TB.

Frames come at ``frame_rate_hz`` (60 Hz): frame k is sampled at t_k = k / rate on the simulated
clock with the pose of the first ``update`` at or after t_k, and carries the frame number
k + an arbitrary start. It becomes available ``latency_s`` later (the reply of a BX/TX poll can
only return frames already available). Each frame:

* position: true marker origin in T + Gaussian noise, ``noise_mm`` RMS per axis (seeded);
* rotation: the true rotation tracker<-marker times a small random rotation whose angle per axis
  has RMS noise_mm / ROT_NOISE_LEVER_MM (the same noise seen across a marker of that radius);
* error_mm: the RMS fit error the tracker would report, ~0.6 noise_mm with 10 % spread;
* visible: False with probability ``dropout_prob``, independently per frame (the tool is
  reported missing; its position, quaternion and error are then NaN);
* out_of_volume: the marker is beyond ``volume_radius_mm`` of the tracker origin (the pose is
  still reported, as the Polaris does with its partly-out-of-volume flag).

The random stream draws the same numbers for every frame whatever its outcome, so a seed fixes
the noise of frame k.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from controller.rig_config import TrackerSimParams

__all__ = [
    "FIT_ERROR_PER_NOISE",
    "ROT_NOISE_LEVER_MM",
    "TrackerFrame",
    "TrackerModel",
    "TrackerModelError",
]

ROT_NOISE_LEVER_MM = 50.0  # marker radius over which position noise becomes rotation noise
FIT_ERROR_PER_NOISE = 0.6  # reported RMS fit error / per-axis noise RMS
MIN_RING_FRAMES = 64  # frames kept for latest(); more when rate * latency needs it


class TrackerModelError(ValueError):
    """A bad argument to the tracker model."""


@dataclass(frozen=True, eq=False)
class TrackerFrame:
    """One tracker frame of the tip marker (arrays read-only).

    ``position_mm`` (3,): marker origin in the tracker frame. ``quaternion`` (4,): (q0, qx, qy,
    qz), rotation tracker<-marker, q0 >= 0. Both NaN when not visible.
    """

    frame_number: int
    t_s: float
    available_s: float
    visible: bool
    out_of_volume: bool
    position_mm: np.ndarray
    quaternion: np.ndarray
    error_mm: float


class TrackerModel:
    """Samples tracker frames from the simulated tip pose (call ``update`` every plant step)."""

    def __init__(self, params: TrackerSimParams, frame_rate_hz: float = 60.0, *,
                 frame_number_start: int | None = None) -> None:
        if not (isinstance(frame_rate_hz, (int, float)) and math.isfinite(frame_rate_hz)
                and frame_rate_hz > 0):
            raise TrackerModelError(f"frame_rate_hz = {frame_rate_hz!r}: must be positive")
        self.params = params
        self.frame_rate_hz = float(frame_rate_hz)
        self._rng = np.random.default_rng(params.seed)
        self._frame0 = (int(self._rng.integers(0, 1 << 20)) if frame_number_start is None
                        else int(frame_number_start))
        self._R_TB_m = Rotation.from_rotvec(
            np.asarray(params.base_in_tracker_rotvec, float)).as_matrix()
        self._t_TB = np.asarray(params.base_in_tracker_mm, float)
        self._offset = np.asarray(params.marker_offset_mm, float)
        self._ring_n = max(MIN_RING_FRAMES,
                           math.ceil(self.frame_rate_hz * params.latency_s) + 8)
        self._ring: list[TrackerFrame | None] = [None] * self._ring_n
        self._count = 0  # frames produced
        self._next_k: int | None = None  # index of the next frame to sample
        self._next_t = -math.inf
        self._last_t = -math.inf

    # ------------------------------------------------------------------------- geometry

    def T_tracker_base(self) -> tuple[np.ndarray, np.ndarray]:
        """Hidden truth (R (3, 3), t (3,) mm): p_tracker = R p_base + t."""
        return self._R_TB_m.copy(), self._t_TB.copy()

    def marker_in_base(self, tip_pos: np.ndarray, tip_R: np.ndarray) -> np.ndarray:
        """(3,) marker origin in the base frame (mm) for tip position (3,) and rotation (3, 3)."""
        return np.asarray(tip_pos, float) + np.asarray(tip_R, float) @ self._offset

    # ---------------------------------------------------------------------------- frames

    def update(self, t_s: float, tip_pos_B: np.ndarray, tip_R_B: np.ndarray) -> None:
        """Give the tip pose in B at simulated time ``t_s`` (s); samples every frame now due."""
        if t_s < self._last_t:
            raise TrackerModelError(f"time went back: t_s = {t_s} after {self._last_t}")
        self._last_t = t_s
        if self._next_k is None:
            self._next_k = math.ceil(t_s * self.frame_rate_hz - 1e-9)
            self._next_t = self._next_k / self.frame_rate_hz
        if t_s + 1e-12 < self._next_t:
            return
        pos, R = self._check_pose(tip_pos_B, tip_R_B)
        while self._next_t <= t_s + 1e-12:
            self._sample(self._next_k, self._next_t, pos, R)
            self._next_k += 1
            self._next_t = self._next_k / self.frame_rate_hz

    def latest(self, t_s: float) -> TrackerFrame | None:
        """The newest frame with ``available_s <= t_s``, or None when there is none yet."""
        n = min(self._count, self._ring_n)
        for j in range(n):
            frame = self._ring[(self._count - 1 - j) % self._ring_n]
            if frame is not None and frame.available_s <= t_s:
                return frame
        return None

    @property
    def frames_produced(self) -> int:
        """Number of frames sampled so far."""
        return self._count

    def _check_pose(self, tip_pos: np.ndarray, tip_R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = np.asarray(tip_pos, float)
        R = np.asarray(tip_R, float)
        if p.shape != (3,) or R.shape != (3, 3):
            raise TrackerModelError(f"tip pose must be (3,) and (3, 3), got {p.shape} and "
                                    f"{R.shape}")
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(R))):
            raise TrackerModelError("tip pose must be finite")
        return p, R

    def _sample(self, k: int, t_k: float, tip_pos: np.ndarray, tip_R: np.ndarray) -> None:
        par = self.params
        rng = self._rng
        noise = rng.standard_normal(3) * par.noise_mm
        rot_noise = rng.standard_normal(3) * (par.noise_mm / ROT_NOISE_LEVER_MM)
        fit = par.noise_mm * FIT_ERROR_PER_NOISE * (1.0 + 0.1 * rng.standard_normal())
        dropped = rng.random() < par.dropout_prob

        p_true = self._R_TB_m @ self.marker_in_base(tip_pos, tip_R) + self._t_TB
        out_of_volume = bool(np.linalg.norm(p_true) > par.volume_radius_mm)
        if dropped:
            position = np.full(3, np.nan)
            quat = np.full(4, np.nan)
            error = math.nan
        else:
            position = p_true + noise
            R_marker = Rotation.from_rotvec(rot_noise).as_matrix() @ self._R_TB_m @ tip_R
            quat = Rotation.from_matrix(R_marker).as_quat(scalar_first=True, canonical=True)
            error = max(0.0, float(fit))
        position.setflags(write=False)
        quat.setflags(write=False)
        frame = TrackerFrame(
            frame_number=self._frame0 + k,
            t_s=t_k,
            available_s=t_k + par.latency_s,
            visible=not dropped,
            out_of_volume=out_of_volume,
            position_mm=position,
            quaternion=quat,
            error_mm=error,
        )
        self._ring[self._count % self._ring_n] = frame
        self._count += 1
