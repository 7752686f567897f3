"""Calibration primitives on ``tdcr sim`` against the simulator's hidden ground truth.

``truth_errors`` compares a zeroing and a registration with the rig file's ``[plant]`` values
(what only the simulator knows). ``python -m calibration.sim_check --rig PATH [--json OUT]``
starts ``tdcr sim`` in lockstep, runs pre-flight, zeroing and registration over the real
transports, prints the errors and robot-time durations and optionally writes them as JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from calibration.registration import Registration
from calibration.zeroing import ZeroingResult

__all__ = ["main", "run_on_sim", "truth_errors"]


def truth_errors(rig: Any, zero: ZeroingResult, reg: Registration) -> dict[str, float]:
    """Errors against the hidden truth: zero (mm, worst tendon), T_T<-B (mm, deg), marker
    offset (mm), and the fit's own pose residual RMS (mm)."""
    pp = rig.plant
    tp = pp.tracker
    truth_zero = np.asarray(pp.tendon_slack_mm) + pp.pretension_n / pp.tendon_stiffness_n_per_mm
    R_true = Rotation.from_rotvec(tp.base_in_tracker_rotvec).as_matrix()
    return {
        "pretension_error_mm": float(np.max(np.abs(np.asarray(zero.zero_mm) - truth_zero))),
        "registration_error_mm": float(np.linalg.norm(reg.t_tb - np.asarray(
            tp.base_in_tracker_mm))),
        "registration_error_deg": math.degrees(
            Rotation.from_matrix(reg.R_tb @ R_true.T).magnitude()),
        "marker_offset_error_mm": float(np.linalg.norm(
            np.asarray(reg.marker_offset_mm) - np.asarray(tp.marker_offset_mm))),
        "residual_rms_mm": float(reg.residual_rms_mm),
    }


def run_on_sim(rig_path: str | Path, lockstep: bool = True) -> dict[str, Any]:
    """Pre-flight, zeroing and registration on ``tdcr sim`` of ``rig_path`` (lockstep, or its
    real-time clock)."""
    from calibration.pose_sweep import register
    from calibration.preflight import run_preflight
    from calibration.rig_io import RigIO
    from calibration.zeroing import zero_tendons
    from controller.rig_config import load_rig
    from simulator.sim_process import SimProcess, rig_on_sim

    rig = load_rig(rig_path)
    with SimProcess(*(["--lockstep"] if lockstep else []), "--rig", str(rig_path)) as sp, \
            rig_on_sim(sp, rig, shutdown=True) as (drives, client, handle):
        io = RigIO(drives, client, rig, lockstep=lockstep, handle=handle)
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


GOALS = {"pretension_error_mm": 0.05, "registration_error_mm": 0.3,
         "registration_error_deg": 0.1, "marker_offset_error_mm": 0.3}


def main(argv: list[str] | None = None) -> int:
    """CLI: run on the simulator, print a table, write JSON."""
    p = argparse.ArgumentParser("python -m calibration.sim_check", description=__doc__)
    p.add_argument("--rig", required=True, help="rig file with hidden [plant] values")
    p.add_argument("--json", help="write the figures here")
    p.add_argument("--realtime", action="store_true", help="the simulator's real-time clock "
                   "instead of lockstep")
    args = p.parse_args(argv)
    res = run_on_sim(args.rig, lockstep=not args.realtime)
    print(f"{'figure':28s} {'measured':>10s} {'goal':>8s}")
    for key in ("pretension_error_mm", "registration_error_mm", "registration_error_deg",
                "marker_offset_error_mm", "residual_rms_mm", "preflight_s", "zeroing_s",
                "registration_s", "duration_s", "wall_s"):
        goal = f"< {GOALS[key]:g}" if key in GOALS else ""
        print(f"{key:28s} {res[key]:10.4f} {goal:>8s}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
