"""A lab's path learned end to end: ``tdcr run --trajectory FILE`` on ``tdcr sim --lockstep``,
per loop the tracker-measured error beside the true one.

``python -m benchmarks.path_run [--trajectory examples/spiral.csv] [--loops 10] [--bundle B]
[--json PATH]`` calibrates once (``tdcr calibrate`` on a lockstep simulator, unless a bundle
is given), then runs the path from the paper's de novo start with online learning, the
simulator writing its truth log. It prints per loop the RMVDPE and MVDPE of the filtered tip
(what the controller judges by), the true MVDPE (the simulator's tip, joined afterwards; the
run never sees it) and the mode after the loop, beside the paper's 1 % threshold. An open path
(``examples/raster.csv``) runs once, and its rows are its segments of a pool's worth of points.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from benchmarks.faults import calibrate
from benchmarks.report import machine_info, parser, print_rows, write_json
from controller.path_file import load_path
from controller.rig_config import default_rig_path, load_rig
from simulator.sim_process import SimProcess
from simulator.truth_log import truth_figures

ROOT = Path(__file__).resolve().parents[1]


def run_path(work: Path, trajectory: Path, loops: int, bundle: Path | None) -> dict[str, Any]:
    """Calibrate (unless ``bundle``), run ``trajectory`` for ``loops``; the JSON document."""
    rig_path = work / "rig.toml"
    rig_path.write_text(default_rig_path().read_text())
    if bundle is None:
        print("calibrating once (tdcr calibrate on tdcr sim --lockstep) ...", file=sys.stderr,
              flush=True)
        bundle = calibrate(work, rig_path)
    out, truth = work / "run", work / "run.truth.csv"
    closed = load_path(trajectory, load_rig(rig_path)).closed
    count = ["--loops", str(loops)] if closed else []  # an open path runs once
    with SimProcess("--lockstep", "--rig", str(rig_path), "--truth-log", str(truth)) as sp:
        proc = subprocess.run(
            [sys.executable, "-m", "tdcr.cli", "run", "--rig", str(rig_path), "--calibration",
             str(bundle / "calibration.json"), "--trajectory", str(trajectory.resolve()),
             *count, "--bus", sp.bus, "--tracker-port", sp.pty, "--lockstep",
             "--quiet", "--out", str(out)],
            cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True,
            text=True, timeout=3600)
    if proc.returncode != 0:
        raise SystemExit(f"benchmarks.path_run: tdcr run exited {proc.returncode}:\n"
                         f"{proc.stderr[-3000:]}")
    summary = json.loads((out / "summary.json").read_text())
    true = truth_figures(out, truth, load_rig(rig_path))
    return {"machine": machine_info(), "trajectory": str(trajectory), "closed": closed,
            "segment_points": summary["segment_points"], "loops": [
        {"loop": r["loop"], "rmvdpe_pct": round(r["rmvdpe_pct"], 3),
         "mvdpe_mm": round(r["mvdpe_mm"], 3), "true_mvdpe_mm": round(t["true_mvdpe_mm"], 3),
         "mode_after": r["mode_after"]}
        for r, t in zip(summary["loops"], true["loops"], strict=True)],
        "truth_rows_matched": true["matched"],
        "application_mode_reached": summary["application_mode_reached"],
        "threshold_pct": load_rig(rig_path).learning.threshold_pct}


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--trajectory", type=Path, default=ROOT / "examples" / "spiral.csv")
    p.add_argument("--loops", type=int, default=10)
    p.add_argument("--bundle", type=Path, help="use this calibration bundle (skip calibrating)")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="tdcr-path-") as tmp:
        doc = run_path(Path(tmp), args.trajectory,
                       args.loops, args.bundle.resolve() if args.bundle else None)
    unit = "loop" if doc["closed"] else f"segment ({doc['segment_points']} points)"
    rows = [(f"{unit} {r['loop']}: RMVDPE, MVDPE (true MVDPE)",
             f"{r['rmvdpe_pct']:.2f} %, {r['mvdpe_mm']:.2f} mm ({r['true_mvdpe_mm']:.2f} mm)",
             f"<= {doc['threshold_pct']:g} % once learned", r["mode_after"])
            for r in doc["loops"]]
    print_rows(f"{args.trajectory.name}: learning on tdcr sim --lockstep", rows)
    write_json(args.json, doc)
    return 0 if doc["application_mode_reached"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
