"""Kalman filter of the tip position in the robot base frame B, timed by tracker frame numbers.

State: tip position (x, y, z) in mm and velocity (vx, vy, vz) in mm/s, frame B. Motion model:
constant velocity driven by white acceleration of spectral density q = ``process_accel_mm_s2``
(read as (mm/s^2)^2/Hz), per axis over a step dt::

    F = [[1, dt], [0, 1]],   Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]

Measurement: the tip position in B with noise sigma = ``measurement_noise_mm`` per axis. The
three axes have the same model and noise, so the 6x6 covariance stays block diagonal with three
equal 2x2 blocks; the filter keeps one 2x2 block and the maths written out in scalars, which is
the same filter as filterpy's ``KalmanFilter`` on the 6-state model (a test checks this) at a
fraction of its cost and with no allocation per tick.

Timing: a tracker frame k was sampled at t_k = t0 + k / frame_rate_hz on the tracker's clock.
The host-time offset t0 is estimated from arrivals, t0 ~ received_s - latency_s - k / rate,
keeping the smallest such value (an arrival is never early, it may be late), allowed to creep up
by at most ``CLOCK_DRIFT_MAX`` s/s so that a slow tracker clock is followed. The filter holds its
posterior at the time of the last fused frame and predicts from there to "now" on every tick
(:meth:`TipFilter.predict`), so the estimate the loop reads refers to the current tick, not to
when the frame was sampled or arrived.

Manoeuvres (the corners of the rectangle and the triangle, where the tip turns within a frame
or two and a constant-velocity prediction runs on along the old side):

* a frame whose normalised innovation d is above ``manoeuvre_sigma`` is fused with more
  white acceleration over its step, Q' = q' [[dt^3/3, dt^2/2], [dt^2/2, dt]]
  with q' > q chosen so that d' = ``manoeuvre_sigma`` exactly (counted in ``manoeuvres``): the
  gains rise for that update, the velocity's most, and are back to normal at the next frame;
* the gate is taken against the innovation covariance of the sharpest turn, S + q_m dt^3/3
  with q_m = ``manoeuvre_accel_mm_s2`` (0: S alone): a turn a little past the plain gate is
  fused as above, an outlier beyond what the tip can do is not;
* a frame outside the gate is held as pending; when ``CONFIRM_FRAMES`` (3) gated frames in a
  row each lie within ``max_tip_speed_mm_s`` * dt + gate * sqrt(2) * sigma of the one before,
  they are a jump of the tip, not outliers: the filter restarts at the newest with the last
  step's velocity (not zero) and the covariance of a two-point difference (counted in
  ``jumps`` and ``reinitialised``; the chain's frames are then no longer counted as gated;
  ``last_jump_mm`` / ``max_jump_mm``: how much farther the chain's first frame lies from the
  last accepted estimate than the tip can move in the time between, ``max_tip_speed_mm_s`` x
  dt + the tolerance above; 0 for a turn or a start, which the tip makes within its reach. A
  step beyond it is the measurement frame moving, a bumped camera, and the loop stops on it,
  ``safety.frame_jump_stop_mm``).
  A single outlier stays rejected (the frame after it is near the prediction again), and so
  does a burst of outliers scattered round the tip (reflections: two or three of them in a
  row rarely agree); while frames are being gated the manoeuvre widening of the gate is that
  of one frame, not of the time since the last accepted one.

Rules: a frame whose number is not newer than the last one seen is ignored (counted as
duplicate when equal, stale when older); a frame with the tool missing or a non-finite position
only counts as missing (prediction goes on); a frame whose Mahalanobis distance
d = sqrt(nu^T S^-1 nu) exceeds ``gate_sigma`` (against the widened S above) is rejected and
counted as gated, unless frames after it confirm it; when the last ``REINIT_AFTER_REJECTS``
gated frames cluster (all within half the tip's reach over their span, plus the tolerance
above, of their centroid: the filter, not the frames, is off) the filter restarts at the
newest with zero velocity (counted), so it cannot lock itself out. After a loss the first
frames must confirm each other the same way before the filter restarts on them. ``lost`` is
true when no frame has been accepted for more than ``tracker_lost_s`` of frame time before
"now" (and before the first frame). With ``manoeuvre_sigma = inf``,
``manoeuvre_accel_mm_s2 = 0`` and ``max_tip_speed_mm_s = 0`` (no chains: after a loss or
``REINIT_AFTER_REJECTS`` gated frames it restarts at the next frame) the filter is the plain
constant-velocity one (the filterpy test's).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from controller.rig_config import LoopConfig, RigConfig, SafetyConfig, TrackerConfig

__all__ = [
    "CLOCK_DRIFT_MAX",
    "CONFIRM_FRAMES",
    "INITIAL_VELOCITY_SIGMA_MM_S",
    "REINIT_AFTER_REJECTS",
    "FuseResult",
    "Registration",
    "TipFilter",
    "TipFilterError",
    "quat_to_matrix",
]

CLOCK_DRIFT_MAX = 1e-3  # s/s the frame-time offset may rise per second (crystals: ~5e-5)
INITIAL_VELOCITY_SIGMA_MM_S = 50.0  # velocity uncertainty when the filter (re)starts
REINIT_AFTER_REJECTS = 6  # gated frames in a row (0.1 s at 60 Hz) that, clustered, restart it
CONFIRM_FRAMES = 3  # gated frames in a row, each within reach of the last, that restart it
_WRAP = 1 << 32  # NDI frame numbers are 32-bit counters
_HALF_WRAP = 1 << 31


class TipFilterError(ValueError):
    """A bad argument to the tip filter or the registration."""


class FuseResult(IntEnum):
    """What :meth:`TipFilter.fuse` did with a frame."""

    ACCEPTED = 0
    INITIALISED = 1  # first frame, or a restart: after a loss, a run of gated frames, a jump
    GATED = 2  # outlier: Mahalanobis distance above the gate
    STALE = 3  # older than the last frame seen
    DUPLICATE = 4  # the same frame number again (the loop polls faster than the tracker)
    MISSING = 5  # tool missing or position not finite


def quat_to_matrix(q0: float, qx: float, qy: float, qz: float, out: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion (q0 scalar first), normalised, written to ``out``."""
    n = math.sqrt(q0 * q0 + qx * qx + qy * qy + qz * qz)
    if not n > 0.0:
        raise TipFilterError(f"quaternion ({q0}, {qx}, {qy}, {qz}) has no direction")
    w, x, y, z = q0 / n, qx / n, qy / n, qz / n
    out[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    out[0, 1] = 2.0 * (x * y - w * z)
    out[0, 2] = 2.0 * (x * z + w * y)
    out[1, 0] = 2.0 * (x * y + w * z)
    out[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    out[1, 2] = 2.0 * (y * z - w * x)
    out[2, 0] = 2.0 * (x * z - w * y)
    out[2, 1] = 2.0 * (y * z + w * x)
    out[2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return out


@dataclass(frozen=True, eq=False)
class Registration:
    """Tracker-to-base registration: p_B = R p_T + t, plus the marker offset from the tip.

    ``R`` (3, 3) rotation base<-tracker, ``t`` (3,) mm (the tracker origin in B),
    ``marker_offset_mm`` (3,): marker origin in the tip frame, ``marker_rotation`` (3, 3):
    R_tip<-M, the marker's axes in the tip frame (identity: marker axes = tip axes).
    The per-tick path (:meth:`tracker_to_base` with ``out``) does not allocate; one instance
    belongs to one thread (it keeps scratch buffers).
    """

    R: np.ndarray
    t: np.ndarray
    marker_offset_mm: np.ndarray
    marker_rotation: np.ndarray | None = None

    def __post_init__(self) -> None:
        R = np.array(self.R, dtype=float)
        t = np.array(self.t, dtype=float).reshape(-1)
        off = np.array(self.marker_offset_mm, dtype=float).reshape(-1)
        R_tm = np.eye(3) if self.marker_rotation is None else np.array(self.marker_rotation,
                                                                        dtype=float)
        if R.shape != (3, 3) or t.shape != (3,) or off.shape != (3,) or R_tm.shape != (3, 3):
            raise TipFilterError(f"registration needs R (3, 3), t (3,), marker offset (3,), "
                                 f"marker rotation (3, 3); got {R.shape}, {t.shape}, "
                                 f"{off.shape}, {R_tm.shape}")
        for name, arr in (("R", R), ("t", t), ("marker_offset_mm", off),
                          ("marker_rotation", R_tm)):
            if not np.all(np.isfinite(arr)):
                raise TipFilterError(f"registration {name} must be finite")
        for name, arr in (("R", R), ("marker_rotation", R_tm)):
            if not (np.allclose(arr @ arr.T, np.eye(3), atol=1e-6) and np.linalg.det(arr) > 0):
                raise TipFilterError(f"registration {name} is not a rotation matrix")
        for name, arr in (("R", R), ("t", t), ("marker_offset_mm", off),
                          ("marker_rotation", R_tm)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "_offset_m", R_tm.T @ off)  # the offset in marker axes
        object.__setattr__(self, "_rot", np.empty((3, 3)))
        object.__setattr__(self, "_tmp", np.empty(3))

    @classmethod
    def from_tracker_pose(cls, R_TB: np.ndarray, t_TB: np.ndarray,
                          marker_offset_mm: np.ndarray,
                          marker_rotation: np.ndarray | None = None) -> Registration:
        """From the base pose in the tracker frame: p_T = R_TB p_B + t_TB (mm)."""
        R_TB = np.asarray(R_TB, dtype=float)
        t_TB = np.asarray(t_TB, dtype=float)
        return cls(R_TB.T, -R_TB.T @ t_TB, marker_offset_mm, marker_rotation)

    @classmethod
    def from_calibration(cls, reg: object) -> Registration:
        """From a calibration result with ``R_tb``, ``t_tb``, ``marker_offset_mm`` and
        ``marker_rotation`` (quaternion q0 first, R_tip<-M), as
        ``calibration.registration.Registration`` has them."""
        q = np.asarray(reg.marker_rotation, dtype=float)  # type: ignore[attr-defined]
        R_tm = quat_to_matrix(float(q[0]), float(q[1]), float(q[2]), float(q[3]),
                              np.empty((3, 3)))
        return cls.from_tracker_pose(reg.R_tb, reg.t_tb,  # type: ignore[attr-defined]
                                     reg.marker_offset_mm, R_tm)  # type: ignore[attr-defined]

    @classmethod
    def identity(cls, marker_offset_mm: np.ndarray = (0.0, 0.0, 0.0)) -> Registration:
        """Tracker frame = base frame (tests, or data already in B)."""
        return cls(np.eye(3), np.zeros(3), np.asarray(marker_offset_mm, dtype=float))

    def tracker_to_base(self, p_T: np.ndarray, q_T: np.ndarray,
                        out: np.ndarray | None = None) -> np.ndarray:
        """Tip position (3,) in B, mm, from the marker position ``p_T`` (mm, frame T) and its
        orientation ``q_T`` (q0, qx, qy, qz; rotation tracker<-marker).

        tip_B = R (p_T - R_T<-M(q) R_tip<-M^T offset) + t. Writes into ``out`` when given (no
        allocation).
        """
        rot = quat_to_matrix(float(q_T[0]), float(q_T[1]), float(q_T[2]), float(q_T[3]),
                             self._rot)  # type: ignore[attr-defined]
        tmp = self._tmp  # type: ignore[attr-defined]
        np.dot(rot, self._offset_m, out=tmp)  # type: ignore[attr-defined]
        np.subtract(p_T, tmp, out=tmp)
        if out is None:
            out = np.empty(3)
        np.dot(self.R, tmp, out=out)
        np.add(out, self.t, out=out)
        return out


class TipFilter:
    """Constant-velocity Kalman filter of the tip in B; estimate kept at the current tick.

    Per tick: :meth:`fuse` each new tracker frame (tip already in B, see :class:`Registration`),
    then :meth:`predict` to "now"; read :attr:`position` (mm) and :attr:`velocity` (mm/s) at
    "now", or :attr:`fused_position` at :attr:`fused_time_s` (the posterior at the last fused
    frame, the value to pair with encoder positions sampled at that time). Times are host
    monotonic seconds (or the lockstep clock's).

    Manoeuvre settings (None: the rig's ``[loop]`` field of that name):
    ``manoeuvre_sigma``: normalised innovation above which a frame's step gets more process
    noise (``math.inf``: never); ``manoeuvre_accel_mm_s2``: white-acceleration level
    ((mm/s^2)^2/Hz) of the sharpest turn, widens the gate (0: the gate as set);
    ``max_tip_speed_mm_s``: fastest plausible tip, bounds how far apart two gated frames of one
    jump may be (0: no jumps, gated frames are only rejected).
    """

    def __init__(self, loop: LoopConfig, tracker: TrackerConfig, safety: SafetyConfig, *,
                 manoeuvre_sigma: float | None = None,
                 manoeuvre_accel_mm_s2: float | None = None,
                 max_tip_speed_mm_s: float | None = None) -> None:
        self.q = float(loop.process_accel_mm_s2)
        self.r2 = float(loop.measurement_noise_mm) ** 2
        self.gate2 = float(loop.gate_sigma) ** 2
        # None: the rig's [loop] value
        if manoeuvre_sigma is None:
            manoeuvre_sigma = loop.manoeuvre_sigma
        if manoeuvre_accel_mm_s2 is None:
            manoeuvre_accel_mm_s2 = loop.manoeuvre_accel_mm_s2
        if max_tip_speed_mm_s is None:
            max_tip_speed_mm_s = loop.max_tip_speed_mm_s
        man = float(manoeuvre_sigma)
        if not man > 0.0:
            raise TipFilterError(f"manoeuvre_sigma = {manoeuvre_sigma!r}: must be > 0 "
                                 "(math.inf: no manoeuvre adaptation)")
        self.man2 = man * man  # above it (and inside the gate) the step gets more process noise
        q_man = float(manoeuvre_accel_mm_s2)
        if not q_man >= 0.0 or q_man == math.inf:
            raise TipFilterError(f"manoeuvre_accel_mm_s2 = {manoeuvre_accel_mm_s2!r}: must be "
                                 "finite and >= 0 (0: the gate as set)")
        self.q_man_max = q_man
        vmax = float(max_tip_speed_mm_s)
        if not vmax >= 0.0:
            raise TipFilterError(f"max_tip_speed_mm_s = {max_tip_speed_mm_s!r}: must be >= 0 "
                                 "(0: no two-frame restart)")
        self.max_speed = vmax
        # two gated frames closer than this plus max_speed * dt are one jump, not two outliers
        self.jump_tol = float(loop.gate_sigma) * math.sqrt(2.0 * self.r2)
        self.frame_period_s = 1.0 / float(tracker.frame_rate_hz)
        self.latency_s = float(tracker.latency_s)
        self.lost_after_s = float(safety.tracker_lost_s)
        self.position = np.zeros(3)  # mm, B, at the last predict time
        self.velocity = np.zeros(3)  # mm/s, B, at the last predict time
        self.fused_position = np.zeros(3)  # mm, B, posterior at fused_time_s
        # posterior at the last fused frame, as Python floats (numpy scalars would allocate)
        self._x = [0.0, 0.0, 0.0]
        self._v = [0.0, 0.0, 0.0]
        self._nu = [0.0, 0.0, 0.0]
        self._pend = [0.0, 0.0, 0.0]  # the last gated frame (mm, B)
        # the last REINIT_AFTER_REJECTS gated frames (mm, B), round robin
        self._ring = [[0.0, 0.0, 0.0] for _ in range(REINIT_AFTER_REJECTS)]
        self.reset()

    @classmethod
    def from_rig(cls, rig: RigConfig) -> TipFilter:
        """A filter with the rig's loop, tracker and safety settings."""
        return cls(rig.loop, rig.tracker, rig.safety)

    def reset(self) -> None:
        """Forget every frame and count (the next frame initialises the filter)."""
        self.initialised = False
        self.fused_time_s = -math.inf  # frame time of the posterior
        self.now_s = -math.inf  # time of position / velocity
        self.last_accepted_s = -math.inf
        self.accepted = self.gated = self.stale = self.duplicates = 0
        self.missing = self.reinitialised = self.manoeuvres = self.jumps = 0
        self.last_distance = math.nan  # Mahalanobis distance of the last fused or gated frame
        # a confirmed jump's size (mm): how much farther its first frame lies from the last
        # accepted estimate than the tip can move in the time between (0: within reach)
        self.last_jump_mm = 0.0
        self.max_jump_mm = 0.0
        self._pa = self._pb = self._pc = 0.0  # 2x2 covariance block [[a, b], [b, c]]
        self._rejects = 0
        self._chain = 0  # gated frames in a row, each within reach of the one before
        self._chain_step = 0.0  # mm the chain's first frame lies beyond the tip's reach
        self._pend_t = -math.inf  # frame time of the pending (gated) frame; -inf: none
        self._k_seen: float | None = None  # unwrapped number of the newest frame seen
        self._raw_seen = 0
        self._offset_s = math.nan  # t0 of the frame clock in host time
        self._offset_at_s = -math.inf  # arrival time of the last offset update
        for i in range(3):
            self._x[i] = self._v[i] = 0.0
        self.position.fill(0.0)
        self.velocity.fill(0.0)
        self.fused_position.fill(0.0)

    # ------------------------------------------------------------------------------ timing

    def frame_time(self, frame_number: int) -> float:
        """Host time (s) at which frame ``frame_number`` was sampled (after the first frame)."""
        if self._k_seen is None:
            raise TipFilterError("frame_time needs at least one frame")
        return self._offset_s + self._unwrap(frame_number) * self.frame_period_s

    def _unwrap(self, frame_number: int) -> float:
        # frames since the first one, as a float (exact to 2^53; floats come from a free list,
        # big ints would be allocated on every tick)
        d = (frame_number - self._raw_seen) % _WRAP
        if d >= _HALF_WRAP:
            d -= _WRAP
        return self._k_seen + d  # type: ignore[operator]

    def _track_offset(self, k: float, received_s: float) -> None:
        o = received_s - self.latency_s - k * self.frame_period_s
        if not self._offset_s <= o:  # first frame (NaN) or an earlier-consistent arrival
            self._offset_s = o
        else:
            self._offset_s = min(o, self._offset_s
                                 + CLOCK_DRIFT_MAX * max(0.0, received_s - self._offset_at_s))
        self._offset_at_s = received_s

    # ------------------------------------------------------------------------------ fusing

    def fuse(self, frame_number: int, p_B: np.ndarray | None, received_s: float) -> FuseResult:
        """Fuse one tracker frame: tip ``p_B`` (3,) mm in B or None when the tool is missing,
        ``received_s`` its arrival time (s). Returns what was done with it."""
        if p_B is None:
            self.missing += 1
            return FuseResult.MISSING
        px, py, pz = float(p_B[0]), float(p_B[1]), float(p_B[2])
        if not (math.isfinite(px) and math.isfinite(py) and math.isfinite(pz)):
            self.missing += 1
            return FuseResult.MISSING
        if self._k_seen is None:
            k = 0.0
        else:
            k = self._unwrap(frame_number)
            if k <= self._k_seen:
                if k == self._k_seen:
                    self.duplicates += 1
                    return FuseResult.DUPLICATE
                self.stale += 1
                return FuseResult.STALE
        self._raw_seen = frame_number if 0 <= frame_number < _WRAP else frame_number % _WRAP
        self._k_seen = k
        self._track_offset(k, received_s)
        t_m = self._offset_s + k * self.frame_period_s
        if not self.initialised:
            self._init_at(t_m, px, py, pz)
            return FuseResult.INITIALISED
        lost = t_m - self.last_accepted_s > self.lost_after_s
        if self.max_speed <= 0.0:  # the plain filter: restart at the measurement
            if lost or self._rejects >= REINIT_AFTER_REJECTS:
                self.reinitialised += 1
                self._init_at(t_m, px, py, pz)
                return FuseResult.INITIALISED
            if self._update(t_m, px, py, pz):
                return FuseResult.ACCEPTED
            self.gated += 1
            self._rejects += 1
            return FuseResult.GATED
        if not lost and self._update(t_m, px, py, pz):
            return FuseResult.ACCEPTED
        return self._reject(t_m, px, py, pz, lost)

    def _update(self, t_m: float, px: float, py: float, pz: float) -> bool:
        """Kalman update with the frame at ``t_m`` (> the fused time); False (nothing changed)
        when it is outside the gate."""
        dt = max(0.0, t_m - self.fused_time_s)
        x, v, nu = self._x, self._v, self._nu
        a, b, c = self._predicted_cov(dt)
        s = a + self.r2
        nu[0] = px - (x[0] + dt * v[0])
        nu[1] = py - (x[1] + dt * v[1])
        nu[2] = pz - (x[2] + dt * v[2])
        d2 = (nu[0] * nu[0] + nu[1] * nu[1] + nu[2] * nu[2]) / s
        self.last_distance = math.sqrt(d2)
        # the gate holds for the largest manoeuvre: a turn a little past the plain gate is fused
        # (inflated below), an outlier beyond what the tip can do is not
        # (over a gap of missing frames the tip may have turned all along; over frames this
        # filter gated, one frame's turn: a burst of outliers must not widen the gate)
        dtw = dt if self._rejects == 0 else min(dt, 2.0 * self.frame_period_s)
        if d2 * s > self.gate2 * (s + self.q_man_max * dtw * dtw * dtw / 3.0):
            return False
        if d2 > self.man2 and dt > 0.0:
            # manoeuvre: more white acceleration over this step, just enough to bring the
            # innovation down to the manoeuvre level; the gains (velocity's most) rise for
            # this update only
            dq = (d2 / self.man2 - 1.0) * s * 3.0 / (dt * dt * dt)
            a += dq * dt * dt * dt / 3.0
            b += dq * dt * dt / 2.0
            c += dq * dt
            s = a + self.r2
            self.manoeuvres += 1
        k0 = a / s
        k1 = b / s
        x[0] += dt * v[0] + k0 * nu[0]
        x[1] += dt * v[1] + k0 * nu[1]
        x[2] += dt * v[2] + k0 * nu[2]
        v[0] += k1 * nu[0]
        v[1] += k1 * nu[1]
        v[2] += k1 * nu[2]
        self._pa = a * self.r2 / s
        self._pb = b * self.r2 / s
        self._pc = c - b * b / s
        self._fused(t_m)
        self.accepted += 1
        return True

    def _reject(self, t_m: float, px: float, py: float, pz: float, lost: bool) -> FuseResult:
        """A frame outside the gate (or the first ones after a loss): gated, unless it ends a
        chain of CONFIRM_FRAMES frames each within reach of the one before (the tip jumped,
        or is seen again: restart from them), or the last REINIT_AFTER_REJECTS gated frames
        cluster (the filter, not the frames, is off: restart at the newest)."""
        pp = self._pend
        dtp = t_m - self._pend_t
        ex, ey, ez = px - pp[0], py - pp[1], pz - pp[2]
        lim = self.max_speed * dtp + self.jump_tol
        self._chain = self._chain + 1 if (dtp < math.inf and
                                          ex * ex + ey * ey + ez * ez <= lim * lim) else 1
        if self._chain == 1:  # a chain starts here: how far from the estimate it begins
            x = self._x
            fx, fy, fz = px - x[0], py - x[1], pz - x[2]
            reach = self.max_speed * max(0.0, t_m - self.fused_time_s) + self.jump_tol
            self._chain_step = math.sqrt(fx * fx + fy * fy + fz * fz) - reach
        ring = self._ring
        n = len(ring)
        slot = ring[self._rejects % n]
        slot[0], slot[1], slot[2] = px, py, pz
        self.gated += 1
        self._rejects += 1
        if self._chain >= CONFIRM_FRAMES:
            self.gated -= CONFIRM_FRAMES  # the chain's frames were no outliers after all
            if not lost:
                self.jumps += 1
                self.last_jump_mm = max(0.0, self._chain_step)
                if self.last_jump_mm > self.max_jump_mm:
                    self.max_jump_mm = self.last_jump_mm
            self.reinitialised += 1
            # restart from the chain: the newest position, the last step's velocity (not
            # zero), the covariance of a two-point difference
            r2, v = self.r2, self._v
            self._init_at(t_m, px, py, pz)
            v[0], v[1], v[2] = ex / dtp, ey / dtp, ez / dtp
            self._pb = r2 / dtp
            self._pc = 2.0 * r2 / (dtp * dtp)
            return FuseResult.INITIALISED
        if self._rejects >= n and self._clustered(n * self.frame_period_s):
            self.reinitialised += 1
            self._init_at(t_m, px, py, pz)
            return FuseResult.INITIALISED
        self._pend_t = t_m
        pp[0], pp[1], pp[2] = px, py, pz
        return FuseResult.GATED

    def _clustered(self, span_s: float) -> bool:
        """True when the last gated frames all lie within what the tip can travel over
        ``span_s`` (half of it, from their centroid) plus the jump tolerance: one place the
        filter does not reach, not a burst of outliers scattered round the tip."""
        ring = self._ring
        n = len(ring)
        cx = sum(r[0] for r in ring) / n
        cy = sum(r[1] for r in ring) / n
        cz = sum(r[2] for r in ring) / n
        lim = 0.5 * self.max_speed * span_s + self.jump_tol
        lim2 = lim * lim
        return all((r[0] - cx) ** 2 + (r[1] - cy) ** 2 + (r[2] - cz) ** 2 <= lim2 for r in ring)

    def _init_at(self, t_m: float, px: float, py: float, pz: float) -> None:
        x = self._x
        x[0], x[1], x[2] = px, py, pz
        v = self._v
        v[0] = v[1] = v[2] = 0.0
        self._pa = self.r2
        self._pb = 0.0
        self._pc = INITIAL_VELOCITY_SIGMA_MM_S ** 2
        self.initialised = True
        self.last_distance = math.nan
        self._fused(t_m)

    def _fused(self, t_m: float) -> None:
        self.fused_time_s = t_m
        self.last_accepted_s = t_m
        self._rejects = 0
        self._chain = 0
        self._pend_t = -math.inf
        fp = self.fused_position
        fp[0], fp[1], fp[2] = self._x[0], self._x[1], self._x[2]

    def _predicted_cov(self, dt: float) -> tuple[float, float, float]:
        a, b, c, q = self._pa, self._pb, self._pc, self.q
        dt2 = dt * dt
        return (a + 2.0 * dt * b + dt2 * c + q * dt2 * dt / 3.0,
                b + dt * c + q * dt2 / 2.0,
                c + q * dt)

    # -------------------------------------------------------------------------- prediction

    def predict(self, now_s: float) -> None:
        """Predict the posterior from the last fused frame to ``now_s`` (s) into
        :attr:`position` / :attr:`velocity`. Before the first frame they stay zero. The
        prediction runs at most ``tracker_lost_s`` past the last fused frame: once the tracker
        is lost the estimate stays there (the loop holds the robot; a velocity extrapolated
        for seconds would put the estimate far from a tip that stands still)."""
        self.now_s = now_s
        if not self.initialised:
            return
        dt = min(max(0.0, now_s - self.fused_time_s), self.lost_after_s)
        x, v, p = self._x, self._v, self.position
        p[0] = x[0] + dt * v[0]
        p[1] = x[1] + dt * v[1]
        p[2] = x[2] + dt * v[2]
        self.velocity[0], self.velocity[1], self.velocity[2] = v[0], v[1], v[2]

    @property
    def lost(self) -> bool:
        """True before the first frame and when no frame was accepted for ``tracker_lost_s``
        before the last :meth:`predict` time."""
        return (not self.initialised) or self.now_s - self.last_accepted_s > self.lost_after_s

    def position_sigma_mm(self, now_s: float | None = None) -> float:
        """1-sigma position uncertainty per axis (mm) at ``now_s`` (default: the last predict)."""
        t = self.now_s if now_s is None else now_s
        if not self.initialised:
            return math.inf
        return math.sqrt(self._predicted_cov(max(0.0, t - self.fused_time_s))[0])

    def covariance(self, now_s: float | None = None) -> np.ndarray:
        """Full 6x6 covariance (state order x, y, z, vx, vy, vz) at ``now_s`` (allocates)."""
        t = self.now_s if now_s is None else now_s
        a, b, c = self._predicted_cov(max(0.0, t - self.fused_time_s))
        P = np.zeros((6, 6))
        for i in range(3):
            P[i, i], P[i, i + 3], P[i + 3, i], P[i + 3, i + 3] = a, b, b, c
        return P
