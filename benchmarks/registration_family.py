"""The registration on a family of robots built off their drawing: its true tip error.

    python -m benchmarks.registration_family [--seeds 0,1] [--plants 12,16] [--json PATH]

For each plant of ``benchmarks.robustness.sample_plants`` (per seed, as many plants as
``--plants`` gives for it), the registration sweep is run on the simulator's plant in process
(quasi-static, the true zero, no drive dynamics: ``benchmarks.marker_axial.collect``, the
plant's own tracker model and noise) and fitted by ``calibration.registration.fit_registration``
with the drawing's length and the rig file's axial marker offset, as ``tdcr calibrate`` does.
The fit sees the tracker frames only; the simulator's truth then judges it: the true tip error
in x-y at the working bend (``tdcr.sim_check.tip_errors_at_bend``), per plant and as a
distribution (median, 90 %, worst), with the pose residual RMS and the poses dropped. About
2 s a plant. docs/calibration.md, "A robot built off its drawing", has the figures.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.marker_axial import collect
from benchmarks.report import machine_info, print_rows, write_json
from benchmarks.robustness import sample_plants, write_rigs
from calibration.pose_sweep import DEFAULT_BEND_RAD
from calibration.registration import fit_registration
from controller.rig_config import load_rig
from tdcr.sim_check import tip_errors_at_bend

__all__ = ["main", "plant_row"]

SWEEP_SEED = 1  # the tracker model's seed for the sweep


def plant_row(rig_path: Path) -> dict[str, Any]:
    """One plant: the sweep, the fit (no limit on the residual) and its true tip error."""
    rig = load_rig(rig_path)
    obs = collect(rig, (DEFAULT_BEND_RAD,), rig.plant.tracker.noise_mm, SWEEP_SEED)
    t0 = time.monotonic()
    reg = fit_registration(obs, rig.robot.length_mm, rig.tracker.marker_offset_mm[2],
                           max_residual_mm=float("inf"))
    fit_s = time.monotonic() - t0
    tip_xy, _ = tip_errors_at_bend(rig, reg)
    return {"tip_error_xy_mm_at_bend": tip_xy, "residual_rms_mm": reg.residual_rms_mm,
            "rejected_poses": len(reg.rejected_poses), "fit_s": fit_s}


def main(argv: list[str] | None = None) -> int:
    """Run the family, print per plant and the distribution, write JSON."""
    ap = argparse.ArgumentParser(prog="python -m benchmarks.registration_family",
                                 description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0,1", help="family seeds, comma-separated")
    ap.add_argument("--plants", default="12,16", help="plants per seed, comma-separated")
    ap.add_argument("--json", metavar="PATH", help="also write the measured figures as JSON")
    args = ap.parse_args(argv)
    seeds = [int(v) for v in args.seeds.split(",")]
    counts = [int(v) for v in args.plants.split(",")]
    if len(counts) != len(seeds) or min(counts) < 1:
        ap.error("--plants needs one count >= 1 per seed")
    t0 = time.monotonic()
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="tdcr-regfamily-") as tmp:
        for seed, n in zip(seeds, counts, strict=True):
            for s in sample_plants(n, seed):
                plant_rig, _ = write_rigs(s, Path(tmp) / f"s{seed}" / s.key)
                row = {"seed": seed, "plant": s.key, **plant_row(plant_rig)}
                rows.append(row)
                print(f"seed {seed} {s.key}: tip error {row['tip_error_xy_mm_at_bend']:.3f} mm, "
                      f"residual {row['residual_rms_mm']:.3f} mm, "
                      f"{row['rejected_poses']} poses dropped, fit {row['fit_s']:.2f} s",
                      flush=True)
    tip = np.array([r["tip_error_xy_mm_at_bend"] for r in rows])
    res = np.array([r["residual_rms_mm"] for r in rows])
    dist = {"median": float(np.median(tip)), "p90": float(np.quantile(tip, 0.9)),
            "worst": float(tip.max()), "residual_rms_worst_mm": float(res.max()), "n": len(rows)}
    print_rows("registration on the family (true tip error in x-y at the working bend, mm)", [
        ("median", f"{dist['median']:.3f}", "", ""), ("90 %", f"{dist['p90']:.3f}", "", ""),
        ("worst", f"{dist['worst']:.3f}", "", ""),
        ("pose residual RMS, worst", f"{dist['residual_rms_worst_mm']:.3f}", "", ""),
        ("plants", str(len(rows)), "", "")])
    write_json(args.json, {"benchmark": "registration_family", "seeds": seeds,
                           "plants_per_seed": counts, "plants": rows,
                           "tip_error_xy_mm_at_bend": dist, "machine": machine_info(),
                           "wall_s": time.monotonic() - t0})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
