"""Tracker-to-base registration and the marker's offset from the tip, from commanded poses.

Frames: B robot base (origin at the base disk centre, z along the straight backbone, x towards
tendon 1), T tracker, M marker (the tool the tracker reports), tip frame at the tip disk centre.
The result is the rigid transform p_T = R_TB p_B + t_TB (and its inverse T_B<-T), the marker
origin's offset o from the tip in the tip frame and the marker's rotation R_tip<-M.

What is known of the poses, without any kinematic model of the bent robot:

* the **straight pose** (zeroed, equal pretension): tip at (0, 0, s);
* poses **swept around the axis at one bend**: by the robot's 90-degree symmetry the tips of
  poses whose directions differ by 90 degrees lie on a circle about the base z axis (one circle
  per class of phi modulo 90 degrees: a diagonal bend of four tendons is not an axial one), at
  the commanded direction phi (phi = 0 towards tendon 1) plus a lag psi that friction gives a
  sweep (the same size with the opposite sign when the sweep runs the other way, by mirror
  symmetry; one lag per direction, since the tendons that carry the bend differ from one
  direction to the next), at unknown radius r and height z; the tip rotations are bends by one
  angle beta towards phi plus their own lag, with a small twist of the same symmetry. Sweep
  both ways: otherwise the lag is taken as zero and biases the x direction.

Each pose gives the marker position p_k and rotation R_k (T <- M, measured, averaged over many
frames with outlier frames dropped). Since R_TB R_tip,k = R_k R_tip<-M^T, the marker origin is
p_k = R_TB c_k + R_k R_tip<-M^T o + t_TB with c_k the tip in B. Least squares over R_TB, t_TB,
(o_x, o_y), R_tip<-M, each circle's (r, z, beta, twist) and each direction's two lags fits all
pose means, positions in mm and orientations in rad weighted by ``ROT_WEIGHT_MM``. Poses whose
position residual is beyond k robust sigmas (and over ``MIN_OUTLIER_POSE_MM``) are dropped one
at a time and the fit repeated.

A robot built off its drawing is not symmetric, and what that does is the fit's main error: a
robot that bends further towards +x than towards -x (a tendon hole 0.3 mm further in) puts its
tips on a circle shifted towards +x and tilted, exactly as a base shifted and tilted would.
Three things keep the two apart. Each pose's tip follows its own measured bend (``_circle_tips``:
the tip orientation says how far this direction bent). The straight pose enters with its whole
position, which pins the axis at the tip's height: a shifted base moves it, a lopsided bend does
not. And the orientations weigh little (10 mm per rad), because friction bends the rod unevenly
along its length, so that a built robot's tip orientation departs from the model by degrees at
some directions. Measured on 28 sampled robots of the robustness family (seeds 0 and 1, the
tracker model's noise; ``python -m benchmarks.registration_family``): the true tip error at the
working bend fell from 0.64 mm median, 2.22 mm worst (the straight pose along the axis only,
one lag per circle, 50 mm per rad) to 0.14 mm median, 0.45 mm worst. A bent straight pose
(friction after zeroing, or lopsided pretension on a thin backbone: 0.05-0.7 mm off the axis
on those robots) is where the controller starts from and comes back to, so the frame through
it is the frame the controller works in.

Not observable from tip poses alone: the marker offset along the tip axis. Shifting it by d and
the base origin by -d along z changes no measurement (each circle's radius changes by -d sin beta
and its height by -d (cos beta - 1)), so ``marker_axial_mm`` (the along-axis offset: the rig
file's ``tracker.marker_offset_mm[2]``, measured as in docs/calibration.md, "The marker's offset
along the tip axis") is an input, not a result; ``Registration.with_marker_axial`` applies
another value to a fit exactly. Only a shape model could tell it: under constant curvature the
circles' (r, z) are fixed by the length and the bend, which leaves the offset observable from
poses at several bends, but the real shape's departure across the chord (gravity sag, friction
shifting the curvature along the backbone) goes straight into it. Measured on the simulated rig
(``python -m benchmarks.marker_axial``) the constant-curvature estimate missed by -2.8 ... +0.8
mm across plausible plants, more than the mount's drawing does: it is not fitted. An error d in
the offset moves the tip estimate of a pose bent by beta by d sin beta sideways and
d (1 - cos beta) along the axis (``axial_tip_error``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "CIRCLE_BEND_RAD",
    "DEFAULT_MAX_RESIDUAL_MM",
    "DEFAULT_OUTLIER_K",
    "PoseMean",
    "PoseObservation",
    "Registration",
    "RegistrationError",
    "axial_note",
    "axial_tip_error",
    "bend_rotation",
    "fit_registration",
    "mean_pose",
]

DEFAULT_MAX_RESIDUAL_MM = 1.0  # want: calibration.registration_max_rms_mm
DEFAULT_OUTLIER_K = 4.0  # frames / poses beyond k robust sigmas (1.4826 MAD) are dropped
MIN_OUTLIER_MM = 0.05  # never call a frame under this an outlier (noise-free data)
# never drop a pose whose position residual is under this: a robot built off its drawing leaves
# 0.1-0.6 mm of honest misfit (and several degrees of orientation misfit at one direction), and
# dropping such a pose loses its direction's azimuth; a bumped or slipped marker is mm off
MIN_OUTLIER_POSE_MM = 1.0
MIN_FRAMES = 5
MIN_CIRCLE_POSES = 4
ROT_WEIGHT_MM = 10.0  # orientation residuals (rad) weighted as position at this lever (mm)
CIRCLE_BEND_RAD = 0.62  # bend of the default 60 mm circle under constant curvature (reports)


class RegistrationError(RuntimeError):
    """Registration refused: too few or bad poses, or a residual over the limit.

    ``registration`` holds the refused fit when there was one (for the report).
    """

    registration: Registration | None = None


@dataclass(frozen=True)
class PoseObservation:
    """Tracker frames at one commanded pose.

    ``kind``: "straight" or "circle"; ``phi_rad``: commanded bend direction about B's z (0 =
    towards tendon 1); ``sweep``: +1 reached sweeping counter-clockwise, -1 clockwise, 0 radially;
    ``circle``: which bend level. ``positions_mm`` (n, 3) in T, ``quaternions`` (n, 4) T <- M,
    (q0, qx, qy, qz); rows with NaN (tool missing) are ignored.
    """

    kind: str
    positions_mm: np.ndarray
    quaternions: np.ndarray
    phi_rad: float = 0.0
    sweep: int = 0
    circle: int = 0


@dataclass(frozen=True)
class PoseMean:
    """Robust mean of one pose's frames: position (3,) mm in T, rotation (3, 3) T <- M."""

    position_mm: np.ndarray
    rotation: np.ndarray
    frames_used: int
    frames_dropped: int


def mean_pose(obs: PoseObservation, outlier_k: float = DEFAULT_OUTLIER_K,
              min_frames: int = MIN_FRAMES) -> PoseMean:
    """Mean of the visible frames after dropping those beyond ``outlier_k`` robust sigmas of the
    median (in position); rotations averaged as quaternions (sign-aligned)."""
    p = np.asarray(obs.positions_mm, dtype=float).reshape(-1, 3)
    q = np.asarray(obs.quaternions, dtype=float).reshape(-1, 4)
    if p.shape[0] != q.shape[0]:
        raise RegistrationError(f"{obs.kind} pose at phi = {math.degrees(obs.phi_rad):.1f} deg: "
                                f"{p.shape[0]} positions but {q.shape[0]} quaternions")
    ok = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(q), axis=1)
    p, q = p[ok], q[ok]
    if p.shape[0] < min_frames:
        raise RegistrationError(
            f"{obs.kind} pose at phi = {math.degrees(obs.phi_rad):.1f} deg: {p.shape[0]} "
            f"visible frames, need {min_frames} (is the tool in view at this pose?)")
    dist = np.linalg.norm(p - np.median(p, axis=0), axis=1)
    keep = dist <= _outlier_threshold(dist, outlier_k)
    p, q = p[keep], q[keep]
    if p.shape[0] < min_frames:
        raise RegistrationError(f"{obs.kind} pose at phi = {math.degrees(obs.phi_rad):.1f} deg: "
                                f"only {p.shape[0]} frames agree with each other")
    q = q * np.where(q @ q[0] < 0, -1.0, 1.0)[:, None]
    qm = q.mean(axis=0)
    qm /= np.linalg.norm(qm)
    R = Rotation.from_quat(qm, scalar_first=True).as_matrix()
    return PoseMean(p.mean(axis=0), R, int(p.shape[0]), int((~keep).sum() + (~ok).sum()))


def _outlier_threshold(values: np.ndarray, k: float, floor: float = MIN_OUTLIER_MM) -> float:
    """Median + k robust sigmas of non-negative residual sizes, at least ``floor``."""
    med = float(np.median(values))
    mad = float(np.median(np.abs(values - med)))
    return max(med + k * 1.4826 * mad, floor)


@dataclass(frozen=True)
class Registration:
    """T_T<-B (p_T = R_TB p_B + t_TB), marker offset in the tip frame and R_tip<-M.

    Quaternions are (q0, qx, qy, qz). Residuals are of pose means in mm.
    """

    rotation_tb: tuple[float, ...]
    translation_tb_mm: tuple[float, ...]
    marker_offset_mm: tuple[float, ...]
    marker_rotation: tuple[float, ...]  # R_tip<-M
    marker_axial_given: bool  # the along-axis offset was an input (not observable)
    residual_rms_mm: float
    residual_max_mm: float
    residuals_mm: tuple[float, ...]  # per pose, NaN for rejected poses
    rejected_poses: tuple[int, ...]
    frames_used: int
    frames_dropped: int
    circle_radius_mm: tuple[float, ...] = ()
    circle_z_mm: tuple[float, ...] = ()
    circle_lag_rad: tuple[float, ...] = ()
    duration_s: float = 0.0  # robot time of the pose sweep (0 when fitted offline)
    extra: dict[str, Any] = field(default_factory=dict)

    # --- transforms

    @property
    def R_tb(self) -> np.ndarray:
        """(3, 3) rotation tracker <- base."""
        return Rotation.from_quat(self.rotation_tb, scalar_first=True).as_matrix()

    @property
    def t_tb(self) -> np.ndarray:
        """(3,) base origin in the tracker frame, mm."""
        return np.asarray(self.translation_tb_mm, dtype=float)

    @property
    def R_bt(self) -> np.ndarray:
        """(3, 3) rotation base <- tracker."""
        return self.R_tb.T

    @property
    def t_bt(self) -> np.ndarray:
        """(3,) tracker origin in the base frame, mm."""
        return -self.R_tb.T @ self.t_tb

    def to_base(self, p_tracker_mm: np.ndarray) -> np.ndarray:
        """Points (..., 3) mm from the tracker frame to the base frame."""
        return (np.asarray(p_tracker_mm, float) - self.t_tb) @ self.R_tb

    def tip_in_base(self, p_marker_mm: np.ndarray, q_marker: np.ndarray) -> np.ndarray:
        """Tip disk centre in B, mm, from marker frames: one frame (position (3,) in T,
        quaternion (4,) T<-M) gives (3,), a batch ((n, 3), (n, 4)) gives (n, 3)."""
        R_tm = Rotation.from_quat(q_marker, scalar_first=True).as_matrix()
        R_mt = Rotation.from_quat(self.marker_rotation, scalar_first=True).as_matrix().T
        o_m = R_mt @ np.asarray(self.marker_offset_mm, float)
        return self.to_base(np.asarray(p_marker_mm, float) - R_tm @ o_m)

    def with_marker_axial(self, axial_mm: float) -> Registration:
        """The same fit with the marker offset along the tip axis set to ``axial_mm`` (mm).

        Exact, by the degeneracy of the module docstring: the base origin moves along B's z
        by the change (the straight pose's tip stays at (0, 0, s)), each circle's radius and
        height move by -d sin beta and -d (cos beta - 1); no pose residual changes.
        """
        if not math.isfinite(axial_mm):
            raise ValueError(f"axial_mm = {axial_mm!r} must be finite")
        d = float(axial_mm) - self.marker_offset_mm[2]
        t = self.t_tb - d * self.R_tb[:, 2]
        bends = np.asarray(self.extra.get("circle_bend_rad", []), float)
        radius, height = self.circle_radius_mm, self.circle_z_mm
        if bends.size == len(radius) == len(height):
            radius = tuple(float(v) for v in np.asarray(radius) - d * np.sin(bends))
            height = tuple(float(v) for v in np.asarray(height) - d * (np.cos(bends) - 1.0))
        return dataclasses.replace(
            self, translation_tb_mm=tuple(float(v) for v in t),
            marker_offset_mm=(*self.marker_offset_mm[:2], float(axial_mm)),
            marker_axial_given=True, circle_radius_mm=radius, circle_z_mm=height,
            extra=dict(self.extra))

    # --- bundle I/O

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (NaN residuals of rejected poses as null)."""
        out: dict[str, Any] = {}
        for name in self.__dataclass_fields__:
            v = getattr(self, name)
            if isinstance(v, tuple):
                v = [None if isinstance(x, float) and math.isnan(x) else x for x in v]
            out[name] = v
        out["extra"] = dict(self.extra)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Registration:
        """Inverse of ``to_dict``; refuses missing keys and bad lengths by name."""
        lengths = {"rotation_tb": 4, "translation_tb_mm": 3, "marker_offset_mm": 3,
                   "marker_rotation": 4}
        kw: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            if f.name not in data:
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                    raise ValueError(f"registration: key {f.name!r} missing")
                continue
            v = data[f.name]
            if f.name in lengths and (not isinstance(v, (list, tuple))
                                      or len(v) != lengths[f.name]):
                raise ValueError(f"registration: {f.name} must be {lengths[f.name]} numbers, "
                                 f"got {v!r}")
            if isinstance(v, (list, tuple)):
                conv = int if f.name == "rejected_poses" else float
                v = tuple(math.nan if x is None else conv(x) for x in v)
            elif f.name == "extra":
                v = dict(v)
            kw[f.name] = v
        return cls(**kw)


def axial_tip_error(axial_error_mm: float, bend_rad: float) -> tuple[float, float]:
    """Tip estimate error (mm) of a pose bent by ``bend_rad`` from an error ``axial_error_mm``
    in the marker offset along the tip axis, the registration fitted with it: (sideways, i.e.
    in B's x-y plane, |d| sin beta; whole, |d| 2 sin(beta / 2)). The straight pose has none:
    the base origin absorbs it."""
    d, b = abs(float(axial_error_mm)), float(bend_rad)
    return d * abs(math.sin(b)), d * 2.0 * abs(math.sin(b / 2.0))


def axial_note(axial_mm: float, registration_bends_rad: Sequence[float] = ()) -> str:
    """One sentence for reports: the axial offset is given, not observable, and what an error
    in it costs at the default circle's bend (0.62 rad) and the registration's own bends."""
    side, whole = axial_tip_error(1.0, CIRCLE_BEND_RAD)
    text = (f"{axial_mm:.3f} mm, not observable from the poses (measure it: docs/calibration.md, "
            "\"The marker's offset along the tip axis\"); each mm of error in it moves the tip "
            f"estimate by {side:.2f} mm sideways ({whole:.2f} mm in all) at bend "
            f"{CIRCLE_BEND_RAD:g} rad "
            "(the 60 mm circle)")
    if len(registration_bends_rad):
        b = max(float(v) for v in registration_bends_rad)
        text += f", {axial_tip_error(1.0, b)[0]:.2f} mm sideways at the registration's {b:.2f} rad"
    return text


def _initial_guess(straight: list[PoseMean], classes: dict[tuple[int, float], list[tuple[
                   PoseObservation, PoseMean]]], length_mm: float, axial: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """R_TB and t_TB from the circles' planes, centres and phases and the straight point."""
    S = np.mean([m.position_mm for m in straight], axis=0)
    normals, xdirs = [], []
    for items in classes.values():
        P = np.array([m.position_mm for _, m in items])
        c0 = P.mean(axis=0)
        _, _, vt = np.linalg.svd(P - c0)
        n = vt[2]
        if np.dot(S - c0, n) < 0:
            n = -n
        u = vt[0] - np.dot(vt[0], n) * n
        u /= np.linalg.norm(u)
        v = np.cross(n, u)
        # algebraic circle fit in the plane: x^2 + y^2 = 2 a x + 2 b y + c
        xy = np.stack([(P - c0) @ u, (P - c0) @ v], axis=1)
        A = np.column_stack([2 * xy, np.ones(len(xy))])
        sol = np.linalg.lstsq(A, (xy**2).sum(axis=1), rcond=None)[0]
        centre = c0 + sol[0] * u + sol[1] * v
        # x axis: each point's direction turned back by its commanded phi (about n)
        acc = np.zeros(3)
        for obs, m in items:
            d = m.position_mm - centre
            d -= np.dot(d, n) * n
            d /= np.linalg.norm(d)
            ca, sa = math.cos(-obs.phi_rad), math.sin(-obs.phi_rad)
            acc += ca * d + sa * np.cross(n, d)
        normals.append(n)
        xdirs.append(acc / np.linalg.norm(acc))
    n = np.mean(normals, axis=0)
    n /= np.linalg.norm(n)
    x = np.mean(xdirs, axis=0)
    x -= np.dot(x, n) * n
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross(n, x), n])
    t = S - R @ np.array([0.0, 0.0, length_mm + axial])
    return R, t


def _class_key(obs: PoseObservation) -> tuple[int, float]:
    """Poses equivalent under the 90-degree symmetry: same circle, same phi modulo 90 deg."""
    return obs.circle, round(math.degrees(obs.phi_rad) % 90.0, 3) % 90.0


def _direction_key(obs: PoseObservation) -> tuple[int, float]:
    """Poses at one commanded direction of one circle (reached sweeping either way)."""
    return obs.circle, round(math.degrees(obs.phi_rad) % 360.0, 3) % 360.0


def bend_rotation(a: float, beta: float, twist: float = 0.0) -> np.ndarray:
    """Rz(a) Ry(beta) Rz(twist - a): a bend by beta towards a, with a small twist."""
    return _bend_rotations(np.array([a], float), np.array([beta], float),
                           np.array([twist], float))[0]


def _bend_rotations(a: np.ndarray, beta: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """``bend_rotation`` for arrays (n,) of directions, bends and twists: (n, 3, 3)."""
    def rz(t: np.ndarray) -> np.ndarray:
        c, s = np.cos(t), np.sin(t)
        out = np.zeros((len(t), 3, 3))
        out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1], out[:, 2, 2] = c, -s, s, c, 1.0
        return out

    c, s = np.cos(beta), np.sin(beta)
    ry = np.zeros((len(beta), 3, 3))
    ry[:, 0, 0], ry[:, 0, 2], ry[:, 1, 1], ry[:, 2, 0], ry[:, 2, 2] = c, s, 1.0, -s, c
    return rz(a) @ ry @ rz(twist - a)


def _circle_tips(r: np.ndarray, z: np.ndarray, a: np.ndarray, beta: np.ndarray,
                 a_tip: np.ndarray, R_tip: np.ndarray, length_mm: float) -> np.ndarray:
    """Tips (n, 3) mm in B of circle poses at azimuths ``a`` whose measured tip orientations in
    B are ``R_tip`` (n, 3, 3) and whose modelled ones are bends by ``beta`` towards ``a_tip``.

    A robot as built is not 90-degree symmetric: holes a tenth of a mm or a degree off bend it a
    little more or less, and a little to the side, at each direction. The tip goes where its own
    bend takes it: the measured bend's departure from the circle's (direction, angle) moves the
    tip's azimuth by the same angle and its radius and height by the constant-curvature slopes
    dr/dbeta, dz/dbeta of a rod of ``length_mm``. A symmetric robot departs by nothing.
    """
    tz = R_tip[:, :, 2]
    db = np.arctan2(np.hypot(tz[:, 0], tz[:, 1]), tz[:, 2]) - beta
    da = (np.arctan2(tz[:, 1], tz[:, 0]) - a_tip + math.pi) % (2.0 * math.pi) - math.pi
    bb = np.maximum(beta, 1e-6)
    sb, cb = np.sin(bb), np.cos(bb)
    rr = r + length_mm * (sb / bb - (1.0 - cb) / bb**2) * db
    return np.column_stack([rr * np.cos(a + da), rr * np.sin(a + da),
                            z + length_mm * (cb / bb - sb / bb**2) * db])


def fit_registration(observations: Sequence[PoseObservation], length_mm: float,
                     marker_axial_mm: float, *, max_residual_mm: float = DEFAULT_MAX_RESIDUAL_MM,
                     outlier_k: float = DEFAULT_OUTLIER_K, min_frames: int = MIN_FRAMES,
                     duration_s: float = 0.0) -> Registration:
    """Least-squares registration with outlier rejection (see the module docstring).

    ``length_mm``: backbone length s; ``marker_axial_mm``: the marker offset along the tip axis
    (not observable). Raises RegistrationError when the poses cannot determine the transform or
    the pose residual RMS exceeds ``max_residual_mm`` (calibration.registration_max_rms_mm).
    """
    if not (math.isfinite(length_mm) and length_mm > 0):
        raise RegistrationError(f"length_mm = {length_mm!r} must be a positive length")
    if not math.isfinite(marker_axial_mm):
        raise RegistrationError(f"marker_axial_mm = {marker_axial_mm!r} must be finite")
    obs = list(observations)
    for k, o in enumerate(obs):
        if o.kind not in ("straight", "circle"):
            raise RegistrationError(f"pose {k}: kind {o.kind!r} must be 'straight' or 'circle'")
        if o.sweep not in (-1, 0, 1):
            raise RegistrationError(f"pose {k}: sweep {o.sweep!r} must be -1, 0 or +1")
    straight_idx = [k for k, o in enumerate(obs) if o.kind == "straight"]
    if not straight_idx:
        raise RegistrationError("no straight pose: it fixes the base origin along the axis "
                                "(tip at (0, 0, s))")
    keys = sorted({_class_key(o) for o in obs if o.kind == "circle"})
    if not keys:
        raise RegistrationError("no circle poses: the bent poses swept around the axis give the "
                                "base z axis and the x direction")
    means = [mean_pose(o, outlier_k, min_frames) for o in obs]
    # a lag is only told apart from the x direction when a class was swept both ways
    has_lag = {c: {o.sweep for o in obs if o.kind == "circle" and _class_key(o) == c}
               >= {-1, 1} for c in keys}
    active = list(range(len(obs)))
    rejected: list[int] = []

    def classes_of(ks: list[int]) -> dict[tuple[int, float], list[tuple[PoseObservation,
                                                                       PoseMean]]]:
        out: dict[tuple[int, float], list[tuple[PoseObservation, PoseMean]]] = \
            {c: [] for c in keys}
        for k in ks:
            if obs[k].kind == "circle":
                out[_class_key(obs[k])].append((obs[k], means[k]))
        return out

    def check_counts(ks: list[int]) -> None:
        if not any(obs[k].kind == "straight" for k in ks):
            raise RegistrationError("every straight pose was rejected as an outlier")
        for c, items in classes_of(ks).items():
            dirs = {round(math.degrees(o.phi_rad) % 360.0, 3) for o, _ in items}
            if len(dirs) < MIN_CIRCLE_POSES:
                raise RegistrationError(
                    f"circle {c[0]}, directions {c[1]:g} deg + k 90 deg: {len(dirs)} distinct "
                    f"directions left, need all {MIN_CIRCLE_POSES} around the axis")

    check_counts(active)
    R_init, t_init = _initial_guess([means[k] for k in straight_idx], classes_of(active),
                                    length_mm, marker_axial_mm)
    R0 = Rotation.from_matrix(np.array([means[k].rotation for k in straight_idx])).mean()
    Rtm_init = R_init.T @ R0.as_matrix()  # tip <- marker, if the straight pose were exact
    nc = len(keys)
    cidx = {c: j for j, c in enumerate(keys)}
    # friction lags the sweep by a different amount at each direction (the tendons that carry
    # the bend there are not the same): one lag of position and of orientation per direction
    dkeys = sorted({_direction_key(o) for o in obs if o.kind == "circle"})
    didx = {d: j for j, d in enumerate(dkeys)}
    NP, ND = 4, 2  # per class: r, z, beta, twist; per direction: lag, orientation lag
    n_glob = 11
    M = np.array([m.rotation for m in means])
    P = np.array([m.position_mm for m in means])
    is_circle = np.array([o.kind == "circle" for o in obs])
    phi = np.array([o.phi_rad for o in obs])
    cls = np.array([cidx[_class_key(o)] if o.kind == "circle" else 0 for o in obs])
    dirs = np.array([didx[_direction_key(o)] if o.kind == "circle" else 0 for o in obs])
    sg = np.array([float(o.sweep) if o.kind == "circle" and has_lag[_class_key(o)] else 0.0
                   for o in obs])

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                       np.ndarray, np.ndarray]:
        R = R_init @ Rotation.from_rotvec(x[0:3]).as_matrix()
        t = x[3:6]
        o = np.array([x[6], x[7], marker_axial_mm])
        Rtm = Rtm_init @ Rotation.from_rotvec(x[8:11]).as_matrix()
        cl = x[n_glob:n_glob + NP * nc].reshape(nc, NP)
        dl = x[n_glob + NP * nc:].reshape(len(dkeys), ND)
        return R, t, o, Rtm, cl, dl

    def residuals(x: np.ndarray, ks: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """Position residuals (n, 3) mm and orientation residuals (n, 3) rad per pose."""
        R, t, o, Rtm, cl, dl = unpack(x)
        k = np.asarray(ks, dtype=int)
        Mk = M[k]
        off = Mk @ (Rtm.T @ o)  # R_TB R_tip o from the measured marker rotation
        R_meas = np.einsum("ji,njk,lk->nil", R, Mk, Rtm)  # each tip's measured orientation in B
        c = np.tile(np.array([0.0, 0.0, length_mm]), (len(k), 1))  # the straight pose
        er = np.zeros((len(k), 3))
        circ = is_circle[k]
        if circ.any():
            kc = k[circ]
            r, z, beta, twist = cl[cls[kc]].T
            lag, olag = dl[dirs[kc]].T
            s_ = sg[kc]
            c[circ] = _circle_tips(r, z, phi[kc] + s_ * lag, beta, phi[kc] + s_ * olag,
                                   R_meas[circ], length_mm)
            R_tip = _bend_rotations(phi[kc] + s_ * olag, beta, s_ * twist)
            er[circ] = Rotation.from_matrix(np.transpose(R_tip, (0, 2, 1))
                                            @ R_meas[circ]).as_rotvec()
        ep = c @ R.T + off + t - P[k]
        return ep, er

    def stacked(x: np.ndarray, ks: list[int]) -> np.ndarray:
        ep, er = residuals(x, ks)
        return np.concatenate([ep.ravel(), ROT_WEIGHT_MM * er.ravel()])

    x0 = np.zeros(n_glob + NP * nc + ND * len(dkeys))
    x0[3:6] = t_init
    for c, items in classes_of(active).items():
        j = n_glob + NP * cidx[c]
        Pb = np.array([R_init.T @ (m.position_mm - t_init) for _, m in items])
        x0[j] = float(np.mean(np.hypot(Pb[:, 0], Pb[:, 1])))
        x0[j + 1] = float(np.mean(Pb[:, 2]))
        tilt = [math.acos(float(np.clip((R_init.T @ m.rotation @ Rtm_init.T)[2, 2], -1, 1)))
                for _, m in items]
        x0[j + 2] = float(np.mean(tilt))
    # imported here: a run that only loads a calibration needs no solver (0.7 s of start-up)
    from scipy.optimize import least_squares

    x = x0
    while True:
        sol = least_squares(lambda v, ks=active: stacked(v, ks), x, method="lm",
                            xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=5000)
        x = sol.x
        ep, er = residuals(x, active)
        e = np.linalg.norm(ep, axis=1)  # by position: the orientation model is the coarser
        thr = _outlier_threshold(e, outlier_k, MIN_OUTLIER_POSE_MM)
        worst = int(np.argmax(e))
        if e[worst] <= thr:
            break
        trial = [k for k in active if k != active[worst]]
        try:
            check_counts(trial)
        except RegistrationError:
            break
        rejected.append(active[worst])
        active = trial
    R, t, o, Rtm, cl, dl = unpack(x)
    ep, er = residuals(x, active)
    e = np.linalg.norm(ep, axis=1)
    rms = float(np.sqrt(np.sum(e**2) / max(1, len(active))))
    circ = [k for k in active if obs[k].kind == "circle"]
    rot_rms = float(np.degrees(np.sqrt(np.mean(np.sum(er[[active.index(k) for k in circ]]**2,
                                                      axis=1)))))
    dir_class = np.zeros(len(dkeys), dtype=int)
    dir_class[dirs[is_circle]] = cls[is_circle]
    class_lag = [float(np.mean(dl[dir_class == j, 0])) for j in range(nc)]
    per_pose = [math.nan] * len(obs)
    for k, v in zip(active, e, strict=True):
        per_pose[k] = float(v)
    reg = Registration(
        rotation_tb=tuple(float(v) for v in Rotation.from_matrix(R).as_quat(
            scalar_first=True, canonical=True)),
        translation_tb_mm=tuple(float(v) for v in t),
        marker_offset_mm=tuple(float(v) for v in o),
        marker_rotation=tuple(float(v) for v in Rotation.from_matrix(Rtm).as_quat(
            scalar_first=True, canonical=True)),
        marker_axial_given=True,
        residual_rms_mm=rms,
        residual_max_mm=float(np.max(e)),
        residuals_mm=tuple(per_pose),
        rejected_poses=tuple(sorted(rejected)),
        frames_used=int(sum(means[k].frames_used for k in active)),
        frames_dropped=int(sum(m.frames_dropped for m in means)),
        circle_radius_mm=tuple(float(v) for v in cl[:, 0]),
        circle_z_mm=tuple(float(v) for v in cl[:, 1]),
        circle_lag_rad=tuple(class_lag[j] if has_lag[c] else 0.0 for j, c in enumerate(keys)),
        duration_s=float(duration_s),
        extra={"rotation_residual_rms_deg": rot_rms,
               "circle_bend_rad": [float(v) for v in cl[:, 2]],
               "direction_lag_rad": {f"{d[0]}:{d[1]:g}": float(dl[j, 0])
                                     for j, d in enumerate(dkeys)},
               "circle_classes": [[c[0], c[1]] for c in keys]},
    )
    if not math.isfinite(rms) or rms > max_residual_mm:
        err = RegistrationError(
            f"registration residual RMS {rms:.3f} mm over {len(active)} poses exceeds the limit "
            f"{max_residual_mm:g} mm (calibration.registration_max_rms_mm): check that the "
            "tool is rigidly mounted, the tracker is steady and the tendons were zeroed")
        err.registration = reg
        raise err
    return reg
