"""Commanded poses for registration: the straight pose, then one bend swept around the axis.

From the zero (straight pose, pretensioned) the robot bends radially to a commanded bend angle
theta towards phi = 0 (tendon 1), then sweeps phi counter-clockwise, a quarter turn to settle
friction and a full turn holding at ``directions`` equally spaced directions, then the same
clockwise, and returns radially. At every hold the tracker frames are collected (after a settle
time covering the position loop and the tracker's latency) into a ``PoseObservation``.

Commanded module positions: q = zero + theta D (cos phi, sin phi, -cos phi, -sin phi) mm, the
constant-curvature displacement pattern, used only for its symmetry; nothing here assumes where
the tip of a bent pose is. Every hold is reached the same way, so the tips lie on a circle about
the base z axis by the robot's 90-degree symmetry when ``directions`` is a multiple of 4.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from calibration.latency import LatencyError, SweepMotion, estimate_latency
from calibration.registration import (
    DEFAULT_MAX_RESIDUAL_MM,
    PoseObservation,
    Registration,
    fit_registration,
)
from calibration.rig_io import RigIO, RigIOError

if TYPE_CHECKING:
    from controller.rig_config import RigConfig

__all__ = [
    "DEFAULT_BEND_RAD",
    "DEFAULT_DIRECTIONS",
    "bend_targets",
    "collect_registration_poses",
    "register",
]

DEFAULT_BEND_RAD = 1.2  # commanded bend (tip ~100 mm off axis on the default rig)
DEFAULT_DIRECTIONS = 8  # holds per turn (a multiple of 4 keeps the 90-degree symmetry)
SWEEP_SPEED_MM_S = 12.0  # fastest tendon speed while sweeping (loaded tendons)
SETTLE_S = 0.12  # position loop + tracker latency + one frame
STRAIGHT_COLLECT_S = 1.5  # the straight pose anchors the origin: more frames
POSE_COLLECT_S = 0.4
WARMUP_RAD = math.pi / 2  # sweep before the first hold of each direction


def bend_targets(zero_mm: Sequence[float], theta_rad: float, phi_rad: float,
                 tendon_radius_mm: float) -> np.ndarray:
    """Module positions (4,) mm for a bend of ``theta_rad`` towards ``phi_rad`` about z."""
    a = theta_rad * tendon_radius_mm
    c, s = math.cos(phi_rad), math.sin(phi_rad)
    return np.asarray(zero_mm, float) + a * np.array([c, s, -c, -s])


def _collect(io: RigIO, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    io.hold(SETTLE_S)
    io.clear_frames()
    io.hold(seconds)
    pos = np.array([f.position_mm for f in io.frames]).reshape(-1, 3)
    quat = np.array([f.quaternion for f in io.frames]).reshape(-1, 4)
    return pos, quat


def _sweep_to(io: RigIO, zero: np.ndarray, theta: float, D: float, phi_from: float,
              phi_to: float, speed: float, motions: list[SweepMotion] | None = None) -> None:
    """Turn the bend from ``phi_from`` to ``phi_to``; with ``motions``, record the segment (the
    encoders on every tick and the frames that arrived) for ``calibration.latency``."""
    omega = speed / (theta * D)  # rad/s so that no tendon exceeds ``speed``
    steps = max(1, math.ceil(abs(phi_to - phi_from) / (omega * io.cycle_s)))
    n0 = len(io.frames)
    times, modules = [], []
    for k in range(1, steps + 1):
        io.tick(bend_targets(zero, theta, phi_from + (phi_to - phi_from) * k / steps, D))
        if motions is not None:
            times.append(io.clock_s)
            modules.append(io.position_mm)
    if motions is not None:
        fr = io.frames[n0:]
        motions.append(SweepMotion(
            sweep=1 if phi_to > phi_from else -1, times_s=np.asarray(times, float),
            modules_mm=np.asarray(modules, float).reshape(-1, 4),
            frame_times_s=np.array([f.time_s for f in fr], float),
            frame_numbers=np.array([f.frame_number for f in fr], float),
            positions_mm=np.array([f.position_mm for f in fr], float).reshape(-1, 3),
            quaternions=np.array([f.quaternion for f in fr], float).reshape(-1, 4)))


def collect_registration_poses(io: RigIO, zero_mm: Sequence[float], tendon_radius_mm: float, *,
                               bend_rad: float = DEFAULT_BEND_RAD,
                               directions: int = DEFAULT_DIRECTIONS,
                               pose_collect_s: float = POSE_COLLECT_S,
                               straight_collect_s: float = STRAIGHT_COLLECT_S,
                               speed_mm_s: float = SWEEP_SPEED_MM_S,
                               motions: list[SweepMotion] | None = None
                               ) -> list[PoseObservation]:
    """Run the pose sweep from the zero and return the observations (straight first).

    Starts and ends at ``zero_mm`` (4,) mm; the caller must have zeroed the tendons. With
    ``motions``, every moving segment around the axis is appended to it (``SweepMotion``).
    """
    if directions < 4 or directions % 4:
        raise RigIOError(f"directions = {directions}: must be a multiple of 4 (>= 4) so the "
                         "poses keep the robot's 90-degree symmetry")
    if not (math.isfinite(bend_rad) and 0.1 <= bend_rad <= 2.5):
        raise RigIOError(f"bend_rad = {bend_rad!r}: must be in [0.1, 2.5] rad")
    zero = np.asarray(zero_mm, float)
    D = float(tendon_radius_mm)
    io.move_to(zero, speed_mm_s)
    obs = [PoseObservation("straight", *_collect(io, straight_collect_s))]
    io.move_to(bend_targets(zero, bend_rad, 0.0, D), speed_mm_s)
    step = 2 * math.pi / directions
    phi = 0.0
    for sweep in (1, -1):
        target = phi + sweep * WARMUP_RAD
        _sweep_to(io, zero, bend_rad, D, phi, target, speed_mm_s, motions)
        phi = target
        for k in range(directions):
            if k:
                _sweep_to(io, zero, bend_rad, D, phi, phi + sweep * step, speed_mm_s, motions)
                phi += sweep * step
            pos, quat = _collect(io, pose_collect_s)
            obs.append(PoseObservation("circle", pos, quat, phi_rad=phi % (2 * math.pi),
                                       sweep=sweep))
    home = round(phi / (2 * math.pi)) * 2 * math.pi
    _sweep_to(io, zero, bend_rad, D, phi, home, speed_mm_s)
    io.move_to(zero, speed_mm_s)
    return obs


def register(io: RigIO, rig: RigConfig, zero_mm: Sequence[float], *,
             marker_axial_mm: float | None = None, max_residual_mm: float = DEFAULT_MAX_RESIDUAL_MM,
             **sweep_kw: Any) -> Registration:
    """Collect the poses and fit them (``fit_registration``); robot time in ``duration_s``.

    ``marker_axial_mm`` (the marker offset along the tip axis, not observable) defaults to the
    rig file's ``tracker.marker_offset_mm[2]``. The tracker's latency measured from the same
    sweep (``calibration.latency``) is in ``extra["tracker_latency"]`` (its ``error`` when the
    sweep could not give it).
    """
    t0 = io.ticks
    motions: list[SweepMotion] = []
    obs = collect_registration_poses(io, zero_mm, rig.robot.tendon_radius_mm, motions=motions,
                                     **sweep_kw)
    axial = rig.tracker.marker_offset_mm[2] if marker_axial_mm is None else marker_axial_mm
    duration = (io.ticks - t0) * io.cycle_s

    def fit() -> Registration:
        reg = fit_registration(obs, rig.robot.length_mm, float(axial),
                               max_residual_mm=max_residual_mm, duration_s=duration)
        try:
            lat: dict[str, Any] = estimate_latency(
                motions, obs, reg, zero_mm, rig.tracker.frame_rate_hz).to_dict()
        except LatencyError as exc:
            lat = {"error": str(exc)}
        return dataclasses.replace(reg, extra={**reg.extra, "tracker_latency": lat})

    return io.run_while_holding(fit)
