"""Calibration primitives on ``tdcr sim`` against the simulator's hidden ground truth.

``truth_errors`` compares a zeroing and a registration with the rig file's ``[plant]`` values
(what only the simulator knows). ``python -m tdcr.sim_check --rig PATH [--json OUT]``
starts ``tdcr sim`` in lockstep, runs pre-flight, zeroing and registration over the real
transports, prints the errors and robot-time durations and optionally writes them as JSON.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from calibration.pose_sweep import register
from calibration.preflight import run_preflight
from calibration.registration import CIRCLE_BEND_RAD, Registration, bend_rotation
from calibration.rig_io import RigIO
from calibration.zeroing import ZeroingResult, zero_tendons
from controller.records.atomic_io import atomic_write_json
from controller.rig_config import load_rig
from simulator.sim_process import SimProcess, rig_on_sim

__all__ = ["TIP_CHECK_BEND_RAD", "main", "run_on_sim", "tip_errors_at_bend", "true_frame_pose",
           "truth_errors"]


TIP_CHECK_BEND_RAD = CIRCLE_BEND_RAD  # the default circle (radius 60 mm) under CC
TIP_CHECK_DIRECTIONS = 16


def true_frame_pose(rig: Any) -> tuple[np.ndarray, np.ndarray]:
    """The hidden pose of the base in the frame the registration maps (R (3, 3), t (3,) mm,
    p_M = R p_B + t): the tracker frame's ``base_in_tracker_*``, or, with ``[tracker]
    reference_rom``, the reference tool's (``reference_in_base_*`` inverted)."""
    from calibration.result import rig_frame

    tp = rig.plant.tracker
    if rig_frame(rig) == "reference":
        R_br = Rotation.from_rotvec(tp.reference_in_base_rotvec).as_matrix()
        return R_br.T, -R_br.T @ np.asarray(tp.reference_in_base_mm, float)
    return (Rotation.from_rotvec(tp.base_in_tracker_rotvec).as_matrix(),
            np.asarray(tp.base_in_tracker_mm, float))


def tip_errors_at_bend(rig: Any, reg: Registration, bend_rad: float = TIP_CHECK_BEND_RAD,
                       directions: int = TIP_CHECK_DIRECTIONS) -> tuple[float, float]:
    """True error of the registration's tip estimate (mean over ``directions`` poses bent by
    ``bend_rad`` on the constant-curvature arc of length s): (in B's x-y plane, 3-D), mm.

    Exact marker frames from the hidden transform and offset (marker axes = tip axes, as the
    simulator's tracker has them); what is left is the registration's error as the controller
    sees the tip, the marker's axial offset included."""
    tp = rig.plant.tracker
    R_tb, t_tb = true_frame_pose(rig)
    o = np.asarray(tp.marker_offset_mm, float)
    s, b = float(rig.robot.length_mm), float(bend_rad)
    r, z = s * (1.0 - math.cos(b)) / b, s * math.sin(b) / b
    exy, e3 = [], []
    for k in range(directions):
        phi = 2.0 * math.pi * k / directions
        tip = np.array([r * math.cos(phi), r * math.sin(phi), z])
        R_tip = bend_rotation(phi, b)
        q = Rotation.from_matrix(R_tb @ R_tip).as_quat(scalar_first=True)
        d = reg.tip_in_base(R_tb @ (tip + R_tip @ o) + t_tb, q) - tip
        exy.append(math.hypot(d[0], d[1]))
        e3.append(float(np.linalg.norm(d)))
    return float(np.mean(exy)), float(np.mean(e3))


def truth_errors(rig: Any, zero: ZeroingResult, reg: Registration) -> dict[str, float]:
    """Errors against the hidden truth: zero (mm, worst tendon), T_T<-B (or, with a reference
    tool, T_R<-B: :func:`true_frame_pose`) (mm, deg; the base
    origin's error also split into its part along B's z and across: along z it is where the
    robot's true length and the given axial marker offset put it, neither observable), the
    marker offset across the tip axis (mm, calibrated) and along it (mm, signed: given - true,
    not observable, see ``calibration.registration``), the true tip error this leaves at bend
    ``TIP_CHECK_BEND_RAD`` (x-y and 3-D, mm) and the fit's own pose residual RMS (mm)."""
    pp = rig.plant
    tp = pp.tracker
    truth_zero = np.asarray(pp.tendon_slack_mm) + pp.pretension_n / pp.tendon_stiffness_n_per_mm
    R_true, t_true = true_frame_pose(rig)  # T <- B, or the reference tool's R <- B
    d_origin = R_true.T @ (reg.t_tb - t_true)  # in the true B
    tip_xy, tip_3d = tip_errors_at_bend(rig, reg)
    return {
        "pretension_error_mm": float(np.max(np.abs(np.asarray(zero.zero_mm) - truth_zero))),
        "registration_error_mm": float(np.linalg.norm(d_origin)),
        "registration_error_deg": math.degrees(
            Rotation.from_matrix(reg.R_tb @ R_true.T).magnitude()),
        "registration_lateral_error_mm": float(np.hypot(d_origin[0], d_origin[1])),
        "registration_axial_error_mm": float(d_origin[2]),
        "length_error_mm": float(pp.length_error_mm),
        "marker_offset_xy_error_mm": float(np.linalg.norm(
            np.asarray(reg.marker_offset_mm[:2]) - np.asarray(tp.marker_offset_mm[:2]))),
        "marker_axial_error_mm": float(reg.marker_offset_mm[2] - tp.marker_offset_mm[2]),
        "tip_error_xy_mm_at_bend": tip_xy,
        "tip_error_mm_at_bend": tip_3d,
        "residual_rms_mm": float(reg.residual_rms_mm),
    }


def run_on_sim(rig_path: str | Path, lockstep: bool = True) -> dict[str, Any]:
    """Pre-flight, zeroing and registration on ``tdcr sim`` of ``rig_path`` (lockstep, or its
    real-time clock)."""

    rig = load_rig(rig_path)
    with SimProcess(*(["--lockstep"] if lockstep else []), "--rig", str(rig_path)) as sp, \
            rig_on_sim(sp, rig, shutdown=True) as (drives, client, tools):
        io = RigIO(drives, client, rig, lockstep=lockstep, tools=tools)
        wall0 = time.monotonic()
        pre = run_preflight(io)
        pre.raise_if_failed()
        t_pre = io.robot_time_s
        zero = zero_tendons(io)
        reg = register(io, rig, zero.zero_mm)
        wall = time.monotonic() - wall0
    out: dict[str, Any] = truth_errors(rig, zero, reg)
    out.update({"preflight_s": t_pre, "zeroing_s": zero.duration_s,
                "registration_s": reg.duration_s, "duration_s": io.robot_time_s,
                "wall_s": wall, "zeroing": zero.to_dict(), "registration": reg.to_dict(),
                "preflight": pre.to_dict()})
    return out


# the base origin's error along B's z is the length's and the axial offset's (not observable):
# its goal is on the part across; the rotation's 0.1 deg holds for a robot as drawn (a robot
# built off it: up to 0.25 deg, docs/plant.md "The robot as built")
GOALS = {"pretension_error_mm": 0.05, "registration_lateral_error_mm": 0.3,
         "registration_error_deg": 0.1, "marker_offset_xy_error_mm": 0.3}


def main(argv: list[str] | None = None) -> int:
    """CLI: run on the simulator, print a table, write JSON."""
    p = argparse.ArgumentParser("python -m tdcr.sim_check", description=__doc__)
    p.add_argument("--rig", required=True, help="rig file with hidden [plant] values")
    p.add_argument("--json", help="write the figures here")
    p.add_argument("--realtime", action="store_true", help="the simulator's real-time clock "
                   "instead of lockstep")
    args = p.parse_args(argv)
    res = run_on_sim(args.rig, lockstep=not args.realtime)
    print(f"{'figure':28s} {'measured':>10s} {'goal':>8s}")
    for key in ("pretension_error_mm", "registration_error_mm", "registration_lateral_error_mm",
                "registration_axial_error_mm", "length_error_mm", "registration_error_deg",
                "marker_offset_xy_error_mm", "marker_axial_error_mm", "tip_error_xy_mm_at_bend",
                "tip_error_mm_at_bend", "residual_rms_mm", "preflight_s", "zeroing_s",
                "registration_s", "duration_s", "wall_s"):
        goal = f"< {GOALS[key]:g}" if key in GOALS else ""
        print(f"{key:28s} {res[key]:10.4f} {goal:>8s}")
    if args.json:
        atomic_write_json(args.json, res)  # temporary file, fsync, rename
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
