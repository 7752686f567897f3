"""Optical tracker model: what an NDI Polaris would report of the tip marker.

The marker sits at a fixed offset from the tip (``marker_offset_mm`` in the tip frame, marker axes
= tip axes). The tracker frame T is at a rigid transform from the robot base B that the
controller never sees (``base_in_tracker_*``, hidden): p_T = R_TB p_B + t_TB. The camera sits at
the origin of T and looks along its z axis (as a Polaris's frame is laid out: the volume lies at
negative z).

Frames come at ``frame_rate_hz`` (60 Hz): frame k is sampled at t_k = k / rate on the simulated
clock with the pose of the first ``update`` at or after t_k, and carries the frame number
k + an arbitrary start. It becomes available ``latency_s`` + U(0, ``latency_jitter_s``) later,
never before the frame ahead of it (frames stay in order; the reply of a BX/TX poll can only
return frames already available). Each frame (parameters of ``[plant.tracker]``):

* position: true marker origin in T + white Gaussian noise, ``noise_mm`` RMS on x and y (across
  the viewing axis) and ``noise_axial_mm`` on z (depth), + a slowly drifting bias, per axis an
  Ornstein-Uhlenbeck process of stationary RMS ``bias_mm`` and correlation time ``bias_time_s``
  (drawn from its stationary law at construction) + with probability ``outlier_prob`` an
  outlier: ``outlier_mm`` x U(0.5, 1.5) in a random direction;
* rotation: the true rotation tracker<-marker times a small random rotation whose angle per axis
  has RMS sigma / ROT_NOISE_LEVER_MM, sigma the per-axis RMS of the position noise (the same
  noise seen across a marker of that radius);
* error_mm: the RMS fit error the tracker would report, ~FIT_ERROR_PER_NOISE sigma with 10 %
  spread, plus OUTLIER_FIT_PER_MM per mm of an outlier's displacement;
* visible: False (the tool reported missing; position, quaternion and error NaN) while a
  two-state Markov chain is in its occluded state (a share ``dropout_prob`` of the frames, in
  bursts of ``dropout_burst_frames``: P(missing | missing before) = p + rho (1 - p),
  P(missing | seen before) = p (1 - rho), rho = 1 - 1 / dropout_burst_frames, so the mean burst
  is dropout_burst_frames / (1 - p) frames and 1 gives independent frames), or when the marker
  faces away: the angle between its +z axis and the direction to the camera above
  ``max_facing_deg``;
* out_of_volume: the marker is beyond ``volume_radius_mm`` of the tracker origin (the pose is
  still reported, as the Polaris does with its partly-out-of-volume flag).

Each frame also carries (``TrackerFrame.reference``) the frame of a **reference tool** fixed to
the robot's base (``reference_in_base_mm`` / ``_rotvec``, hidden): the tracker reports it when
its ROM is loaded (``simulator.ndi_emulator``). Its errors are the tip marker's kind, drawn from
a random stream of its own (so the tip's frames are the same with or without it): white noise,
its own drifting bias, rotation noise of sigma / ``reference_size_mm`` per axis, the fit error;
no outliers or dropouts (it is occluded only by a command, ``tdcr sim``'s ``hide-ref``, or
when it faces away).

The camera can be moved (:meth:`TrackerModel.move_camera`, ``tdcr sim``'s ``camera`` command):
the tracker frame T moves with it, so every tool's pose in T changes from the next frame
sampled on; the robot and the truth in B do not.

The random stream draws the same numbers for every frame whatever its outcome (GAUSS_PER_FRAME
normals and UNIFORM_PER_FRAME uniforms into buffers kept by the model), so a seed fixes the
noise, bias, outliers, jitter and occlusion chain of frame k; only the facing-away test depends
on the pose. A frame costs a few small arrays (those of the frame it returns), no scipy call
(scipy only builds R_TB, once).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from controller.rig_config import TrackerSimParams

__all__ = [
    "FIT_ERROR_PER_NOISE",
    "GAUSS_PER_FRAME",
    "OUTLIER_FIT_PER_MM",
    "ROT_NOISE_LEVER_MM",
    "UNIFORM_PER_FRAME",
    "TrackerFrame",
    "TrackerModel",
    "TrackerModelError",
    "ideal_params",
    "with_noise",
]

ROT_NOISE_LEVER_MM = 50.0  # marker radius over which position noise becomes rotation noise
FIT_ERROR_PER_NOISE = 0.6  # reported RMS fit error / per-axis noise RMS
OUTLIER_FIT_PER_MM = 0.2  # reported fit error added per mm of an outlier's displacement
MIN_RING_FRAMES = 64  # frames kept for latest(); more when rate * latency needs it
# per frame: position noise 3, rotation noise 3, fit error 1, bias steps 3, outlier direction 3
GAUSS_PER_FRAME = 13
# per frame: occlusion chain, outlier or not, outlier size, latency jitter
UNIFORM_PER_FRAME = 4


class TrackerModelError(ValueError):
    """A bad argument to the tracker model."""


def ideal_params(params: TrackerSimParams) -> TrackerSimParams:
    """The same tracker (geometry, seed, base latency) without any of its errors: no noise,
    bias, outliers, jitter or dropouts, the marker seen at every angle."""
    return dataclasses.replace(params, noise_mm=0.0, noise_axial_mm=0.0, bias_mm=0.0,
                               outlier_prob=0.0, latency_jitter_s=0.0, dropout_prob=0.0,
                               max_facing_deg=180.0)


def with_noise(params: TrackerSimParams, noise_mm: float) -> TrackerSimParams:
    """``params`` with white noise ``noise_mm`` (mm RMS) across the viewing axis and the axial
    noise scaled by the same factor; 0: :func:`ideal_params`."""
    noise_mm = float(noise_mm)
    if noise_mm == 0.0:
        return ideal_params(params)
    ratio = params.noise_axial_mm / params.noise_mm if params.noise_mm > 0 else 1.0
    return dataclasses.replace(params, noise_mm=noise_mm, noise_axial_mm=noise_mm * ratio)


@dataclass(frozen=True, eq=False)
class TrackerFrame:
    """One tracker frame of the tip marker (arrays read-only).

    ``position_mm`` (3,): marker origin in the tracker frame. ``quaternion`` (4,): (q0, qx, qy,
    qz), rotation tracker<-marker, q0 >= 0. Both NaN when not visible. ``reference``: the same
    frame of the reference tool on the robot's base (its own ``visible``, pose and error), or
    None where there is none.
    """

    frame_number: int
    t_s: float
    available_s: float
    visible: bool
    out_of_volume: bool
    position_mm: np.ndarray
    quaternion: np.ndarray
    error_mm: float
    reference: TrackerFrame | None = None


def _rot_z(deg: float) -> np.ndarray:
    """(3, 3) rotation by ``deg`` degrees about z."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _quat_from_matrix(m: np.ndarray) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a rotation matrix (3, 3), unit norm (Shepperd's branch choice)."""
    m00, m01, m02 = float(m[0, 0]), float(m[0, 1]), float(m[0, 2])
    m10, m11, m12 = float(m[1, 0]), float(m[1, 1]), float(m[1, 2])
    m20, m21, m22 = float(m[2, 0]), float(m[2, 1]), float(m[2, 2])
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        w, x, y, z = (m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        w, x, y, z = (m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        w, x, y, z = (m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return w / n, x / n, y / n, z / n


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
        # the reference tool on the base: R_BR, t_BR (hidden), its own random stream
        self._R_BR = Rotation.from_rotvec(
            np.asarray(params.reference_in_base_rotvec, float)).as_matrix()
        self._t_BR = np.asarray(params.reference_in_base_mm, float)
        self._ref_rng = np.random.default_rng([int(params.seed), 0x52454600])
        self._ref_gauss = np.empty(10)  # position 3, rotation 3, fit 1, bias steps 3
        self._ref_bias = [float(v) * params.bias_mm for v in self._ref_rng.standard_normal(3)]
        self.camera_moves = 0
        lat, ax = float(params.noise_mm), float(params.noise_axial_mm)
        self._sigma = math.sqrt((2.0 * lat * lat + ax * ax) / 3.0)  # per-axis RMS
        # bias: OU per frame, b <- a b + sqrt(1 - a^2) bias_mm n; stationary at the start
        self._bias_a = math.exp(-1.0 / (self.frame_rate_hz * params.bias_time_s))
        self._bias_b = params.bias_mm * math.sqrt(1.0 - self._bias_a ** 2)
        self._bias = [float(v) * params.bias_mm for v in self._rng.standard_normal(3)]
        # occlusion chain: stationary share p, correlation rho between consecutive frames
        p = float(params.dropout_prob)
        rho = 1.0 - 1.0 / params.dropout_burst_frames
        self._p_stay_missing = p + rho * (1.0 - p)
        self._p_start_missing = p * (1.0 - rho)
        self._occluded = bool(self._rng.random() < p)
        self._cos_facing = (-math.inf if params.max_facing_deg >= 180.0
                            else math.cos(math.radians(params.max_facing_deg)))
        self._gauss = np.empty(GAUSS_PER_FRAME)
        self._unif = np.empty(UNIFORM_PER_FRAME)
        self._ring_n = max(MIN_RING_FRAMES, math.ceil(
            self.frame_rate_hz * (params.latency_s + params.latency_jitter_s)) + 8)
        self._ring: list[TrackerFrame | None] = [None] * self._ring_n
        self._count = 0  # frames produced
        self._next_k: int | None = None  # index of the next frame to sample
        self._next_t = -math.inf
        self._last_t = -math.inf
        self._last_available = -math.inf

    # ------------------------------------------------------------------------- geometry

    def T_tracker_base(self) -> tuple[np.ndarray, np.ndarray]:
        """Hidden truth (R (3, 3), t (3,) mm): p_tracker = R p_base + t."""
        return self._R_TB_m.copy(), self._t_TB.copy()

    def reference_in_tracker(self) -> tuple[np.ndarray, np.ndarray]:
        """Hidden truth: the reference tool's pose in T, (R (3, 3) T <- reference, t (3,) mm)."""
        return self._R_TB_m @ self._R_BR, self._R_TB_m @ self._t_BR + self._t_TB

    def move_camera(self, d_mm: tuple[float, float, float] | np.ndarray, rz_deg: float) -> None:
        """The camera moves by ``d_mm`` (3,) mm along the axes of its frame T as it was, and
        turns by ``rz_deg`` degrees about its own z axis (the viewing axis) at its new place:
        a point fixed in the room, at p in the old T, is then at Rz(-rz) (p - d) in the new T.
        Every frame sampled from now on sees the tools through the new T; the robot does not
        move. Moves add up."""
        d = np.asarray(d_mm, dtype=float).reshape(-1)
        if d.shape != (3,) or not (np.all(np.isfinite(d)) and math.isfinite(rz_deg)):
            raise TrackerModelError(f"camera move ({d_mm!r}, {rz_deg!r}): needs 3 finite mm "
                                    "and a finite angle")
        R = _rot_z(-float(rz_deg))
        self._R_TB_m = R @ self._R_TB_m
        self._t_TB = R @ (self._t_TB - d)
        self.camera_moves += 1

    def marker_in_base(self, tip_pos: np.ndarray, tip_R: np.ndarray) -> np.ndarray:
        """(3,) marker origin in the base frame (mm) for tip position (3,) and rotation (3, 3)."""
        return np.asarray(tip_pos, float) + np.asarray(tip_R, float) @ self._offset

    def marker_in_tracker(self, tip_pos: np.ndarray, tip_R: np.ndarray) -> np.ndarray:
        """(3,) true marker origin in the tracker frame (mm) for a tip pose in B (hidden truth:
        what a frame measures before its errors)."""
        return self._R_TB_m @ (tip_pos + tip_R @ self._offset) + self._t_TB

    def facing_angle_deg(self, tip_pos: np.ndarray, tip_R: np.ndarray) -> float:
        """Angle (deg) between the marker's +z axis and the direction from the marker to the
        camera (the tracker origin), for a tip pose in B; above ``max_facing_deg`` the tool is
        reported missing."""
        p, R = self._check_pose(tip_pos, tip_R)
        return math.degrees(math.acos(max(-1.0, min(1.0, self._facing_cos(p, R)[0]))))

    def _facing_cos(self, tip_pos: np.ndarray, tip_R: np.ndarray) -> tuple[float, np.ndarray]:
        p_true = self.marker_in_tracker(tip_pos, tip_R)
        n_T = self._R_TB_m @ tip_R[:, 2]
        d = math.sqrt(float(p_true @ p_true))
        return (1.0 if d == 0.0 else -float(n_T @ p_true) / d), p_true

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

    @property
    def bias_mm(self) -> np.ndarray:
        """(3,) the drifting bias (mm, frame T) of the last frame sampled (hidden truth)."""
        return np.array(self._bias)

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
        g, u = self._gauss, self._unif
        self._rng.standard_normal(out=g)  # the same draws whatever the frame's outcome
        self._rng.random(out=u)
        # drifting bias (one OU step per frame)
        b, a, bb = self._bias, self._bias_a, self._bias_b
        b[0] = a * b[0] + bb * float(g[7])
        b[1] = a * b[1] + bb * float(g[8])
        b[2] = a * b[2] + bb * float(g[9])
        # occlusion chain
        self._occluded = bool(u[0] < (self._p_stay_missing if self._occluded
                                      else self._p_start_missing))
        outlier = bool(u[1] < par.outlier_prob)
        available = max(t_k + par.latency_s + par.latency_jitter_s * float(u[3]),
                        self._last_available)
        self._last_available = available

        cos_face, p_true = self._facing_cos(tip_pos, tip_R)
        out_of_volume = bool(math.sqrt(float(p_true @ p_true)) > par.volume_radius_mm)
        visible = not self._occluded and cos_face >= self._cos_facing
        if not visible:
            position = np.full(3, np.nan)
            quat = np.full(4, np.nan)
            error = math.nan
        else:
            lat, ax = par.noise_mm, par.noise_axial_mm
            ex = lat * float(g[0]) + b[0]
            ey = lat * float(g[1]) + b[1]
            ez = ax * float(g[2]) + b[2]
            fit = self._sigma * FIT_ERROR_PER_NOISE * (1.0 + 0.1 * float(g[6]))
            if outlier:
                dx, dy, dz = float(g[10]), float(g[11]), float(g[12])
                dn = math.sqrt(dx * dx + dy * dy + dz * dz)
                size = par.outlier_mm * (0.5 + float(u[2]))
                if dn > 0.0:
                    ex += size * dx / dn
                    ey += size * dy / dn
                    ez += size * dz / dn
                    fit += OUTLIER_FIT_PER_MM * size
            position = p_true + np.array((ex, ey, ez))
            quat = self._noisy_quat(tip_R, self._sigma / ROT_NOISE_LEVER_MM)
            error = max(0.0, fit)
        position.setflags(write=False)
        quat.setflags(write=False)
        frame = TrackerFrame(
            frame_number=self._frame0 + k,
            t_s=t_k,
            available_s=available,
            visible=visible,
            out_of_volume=out_of_volume,
            position_mm=position,
            quaternion=quat,
            error_mm=error,
            reference=self._sample_reference(self._frame0 + k, t_k, available),
        )
        self._ring[self._count % self._ring_n] = frame
        self._count += 1

    def _sample_reference(self, number: int, t_k: float, available: float) -> TrackerFrame:
        """The reference tool's frame sampled with the tip's (its own random stream)."""
        par = self.params
        g = self._ref_gauss
        self._ref_rng.standard_normal(out=g)
        b, a, bb = self._ref_bias, self._bias_a, self._bias_b
        b[0] = a * b[0] + bb * float(g[7])
        b[1] = a * b[1] + bb * float(g[8])
        b[2] = a * b[2] + bb * float(g[9])
        R_TR = self._R_TB_m @ self._R_BR
        p_true = self._R_TB_m @ self._t_BR + self._t_TB
        d = math.sqrt(float(p_true @ p_true))
        cos_face = 1.0 if d == 0.0 else -float(R_TR[:, 2] @ p_true) / d
        out_of_volume = bool(d > par.volume_radius_mm)
        if cos_face < self._cos_facing:
            nan3, nan4 = np.full(3, np.nan), np.full(4, np.nan)
            nan3.setflags(write=False)
            nan4.setflags(write=False)
            return TrackerFrame(number, t_k, available, False, out_of_volume, nan3, nan4,
                                math.nan)
        lat, ax = par.noise_mm, par.noise_axial_mm
        position = p_true + np.array((lat * float(g[0]) + b[0], lat * float(g[1]) + b[1],
                                      ax * float(g[2]) + b[2]))
        quat = self._noisy_rotation(R_TR, self._sigma / par.reference_size_mm, g)
        fit = max(0.0, self._sigma * FIT_ERROR_PER_NOISE * (1.0 + 0.1 * float(g[6])))
        position.setflags(write=False)
        quat.setflags(write=False)
        return TrackerFrame(number, t_k, available, True, out_of_volume, position, quat, fit)

    def _noisy_quat(self, tip_R: np.ndarray, rot_sigma: float) -> np.ndarray:
        """Quaternion (w >= 0) of R_noise R_TB tip_R, R_noise from the frame's rotation draws."""
        return self._noisy_rotation(self._R_TB_m @ tip_R, rot_sigma, self._gauss)

    @staticmethod
    def _noisy_rotation(R_true: np.ndarray, rot_sigma: float, g: np.ndarray) -> np.ndarray:
        """Quaternion (w >= 0) of R_noise R_true, R_noise from the draws g[3:6] (per axis
        angle RMS ``rot_sigma`` rad)."""
        w2, x2, y2, z2 = _quat_from_matrix(R_true)
        vx, vy, vz = rot_sigma * float(g[3]), rot_sigma * float(g[4]), rot_sigma * float(g[5])
        ang = math.sqrt(vx * vx + vy * vy + vz * vz)
        if ang > 0.0:
            sh = math.sin(0.5 * ang) / ang
            w1, x1, y1, z1 = math.cos(0.5 * ang), vx * sh, vy * sh, vz * sh
            w = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
            x = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
            y = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
            z = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
        else:
            w, x, y, z = w2, x2, y2, z2
        if w < 0.0:
            w, x, y, z = -w, -x, -y, -z
        return np.array((w, x, y, z))

