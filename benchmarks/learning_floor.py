"""How far the learned model is from its own training data, in the suite's sessions.

Reads the run folders an experiments run left (``tdcr experiment ... --out DIR`` or
``python -m benchmarks.experiments``, whose folder it prints) and, per CCMINN learning session
(free space, constant load, variable load), puts side by side:

* LMVDPE (the loop whose end switched to application mode) and the MVDPE of the open-loop loop
  after it (the final model, frozen), mm;
* the final model's fit of the pairs that trained it: the crossing loop's pairs (filtered tip
  and cable lengths at each point's time, from ``run_log.csv``: the setpoints or the encoders,
  as the rig's ``learning.pair_lengths``; the pool itself is not saved), targets as the
  learner makes them (``Trainer.targets``), mean absolute error of the
  pulled tendons in mm of cable, and times s / 2D, the tip displacement that error makes
  (a cable error moves the tip about that many times as far);
* the same after ``--lbfgs-iterations`` L-BFGS iterations on the pairs' squared error in float64
  from the final weights (not FTRL and far past the learner's 200 ms: how far a converged fit
  of this architecture gets on the same data), and its time.

The open-loop MVDPE is the floor the learning sits on: a learning loop's MVDPE is no lower than
the model's own fit allows, and LMVDPE is the first learning loop below threshold - band.

    python -m benchmarks.learning_floor DIR [--json PATH] [--lbfgs-iterations 1000]
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.load_protocol import lbfgs_refine
from benchmarks.report import machine_info, parser, write_json
from calibration.result import CalibrationResult
from controller.learning.online_training import Trainer, TrainerSpec
from controller.models.weights import read_weights
from controller.records.run_log import read_run_log
from controller.rig_config import RigConfig, load_rig

__all__ = ["EXPERIMENTS", "main", "session_floor"]

#: the experiments whose sessions learn (the closed loop and transfer only apply a model)
EXPERIMENTS = ("free-space", "constant-load", "variable-load")


def _point_pairs(run: Path, loop: int, rig: RigConfig, zero_mm: np.ndarray,
                 summary: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Tips (n, 3) and cable lengths (n, 4), mm, at the point times of ``loop`` (0-based)."""
    log = read_run_log(run / "run_log.csv")
    n = int(summary["points_per_loop"])
    period = float(summary["loop_period_s"])
    times = loop * period + np.arange(n) * period / n
    # the trajectory's clock; a held loop start repeats its time, the last held row is taken
    rows = np.searchsorted(log["traj_t_s"], times + 1e-9) - 1
    if rows[-1] >= len(log["traj_t_s"]) - 1:
        raise ValueError(f"{run}: the run log ends before loop {loop + 1}'s last point")
    tips = np.stack([log[f"filtered_{a}_mm"][rows] for a in "xyz"], axis=1)
    src = "cmd" if rig.learning.pair_lengths == "command" else "act"  # what the pool took
    pos = np.stack([log[f"{src}_p{i}_mm"][rows] for i in range(1, 5)], axis=1)
    return tips, rig.robot.length_mm - (pos - zero_mm)


def _fit_tip_mm(trainer: Trainer, tips: np.ndarray, targets: np.ndarray) -> float:
    """The trainer's weights' distance from the pairs, at the tip (``pool_tip_error_mm``)."""
    with torch.no_grad():
        pred = trainer.model(torch.as_tensor(tips[:, :2], dtype=torch.float32)).numpy()
    return trainer.pool_tip_error_mm(pred.astype(np.float64), targets)


def session_floor(run: Path, zero_mm: np.ndarray, lbfgs_iterations: int) -> dict[str, Any] | None:
    """The figures of one run folder (None: not a CCMINN session that reached application)."""
    summary = json.loads((run / "summary.json").read_text())
    loops = summary.get("loops", [])
    cross = next((k for k, lp in enumerate(loops) if lp["mode_before"] == "LEARNING"
                  and lp["mode_after"] == "APPLICATION"), None)
    weights = run / "weights_final.safetensors"
    if cross is None or not weights.exists() or "ccminn" not in str(summary.get("model")).lower():
        return None
    rig = load_rig(run / "rig.toml")
    wf = read_weights(weights)
    trainer = Trainer(TrainerSpec.from_rig(rig), wf.flat.copy())
    tips, lengths = _point_pairs(run, cross, rig, zero_mm, summary)
    targets = trainer.targets(lengths)
    gain = trainer.spec.s_mm / (2.0 * trainer.spec.D_mm)  # tip mm per cable mm
    fit_tip = _fit_tip_mm(trainer, tips, targets)
    row: dict[str, Any] = {
        "loops_mvdpe_mm": [lp["mvdpe_mm"] for lp in loops],
        "crossing_loop": cross + 1,
        "lmvdpe_mm": loops[cross]["mvdpe_mm"],
        "open_loop_mvdpe_mm": (loops[-1]["mvdpe_mm"] if loops[-1]["mode_before"]
                               == "APPLICATION" else None),
        "tip_per_cable": gain,
        "fit_mm": fit_tip / gain,
        "fit_tip_mm": fit_tip,
    }
    if lbfgs_iterations > 0:
        t0 = time.perf_counter()
        lbfgs_refine(lbfgs_iterations)(trainer, tips, lengths)
        row["lbfgs_s"] = time.perf_counter() - t0
        row["converged_fit_tip_mm"] = _fit_tip_mm(trainer, tips, targets)
        row["converged_fit_mm"] = row["converged_fit_tip_mm"] / gain
    return row


def _mean(rows: Sequence[dict[str, Any]], key: str) -> float | None:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return float(np.mean(vals)) if vals and len(vals) == len(rows) else None


def main(argv: Sequence[str] | None = None) -> int:
    """Measure every learning session of an experiments folder; print, write JSON."""
    ap = parser(__doc__)
    ap.add_argument("dir", type=Path, help="the experiments output folder (with sessions/ and "
                    "calibration.json)")
    ap.add_argument("--lbfgs-iterations", type=int, default=1000,
                    help="L-BFGS iterations of the converged fit (0: skip it)")
    args = ap.parse_args(argv)
    if args.lbfgs_iterations < 0:
        ap.error("--lbfgs-iterations must be >= 0")
    root = args.dir / "sessions"
    if not root.is_dir() or not (args.dir / "calibration.json").exists():
        ap.error(f"{args.dir}: not an experiments folder (needs sessions/ and calibration.json; "
                 "the folder `tdcr experiment --out DIR` wrote)")
    zero = CalibrationResult.load(args.dir / "calibration.json", load_rig()).zero_mm
    torch.set_num_threads(1)
    t0 = time.monotonic()
    results: dict[str, Any] = {}
    print(f"{'session':34} {'loops (MVDPE mm)':34} {'LMVDPE':>7} {'open':>6} "
          f"{'fit':>7} {'x s/2D':>7} {'conv.':>7} {'x s/2D':>7}")
    for exp in EXPERIMENTS:
        rows: dict[str, dict[str, Any]] = {}
        for run in sorted((root / exp).glob("*")):
            if not (run / "summary.json").exists():
                continue
            row = session_floor(run, zero, args.lbfgs_iterations)
            if row is None:
                continue
            rows[run.name] = row
            loops = " ".join(f"{v:.2f}" for v in row["loops_mvdpe_mm"])
            ol = row["open_loop_mvdpe_mm"]
            conv = (f"{row['converged_fit_mm']:7.3f} {row['converged_fit_tip_mm']:7.2f}"
                    if "converged_fit_mm" in row else "")
            print(f"{exp + '/' + run.name:34} {loops:34} {row['lmvdpe_mm']:7.2f} "
                  f"{'-' if ol is None else f'{ol:.2f}':>6} {row['fit_mm']:7.3f} "
                  f"{row['fit_tip_mm']:7.2f} {conv}")
        if not rows:
            continue
        listed = list(rows.values())
        means = {k: _mean(listed, k) for k in ("lmvdpe_mm", "open_loop_mvdpe_mm", "fit_mm",
                                               "fit_tip_mm", "converged_fit_mm",
                                               "converged_fit_tip_mm", "lbfgs_s")}
        results[exp] = {"sessions": rows, "means": means}
        print(f"{'  mean of ' + exp:34} {'':34} " + " ".join(
            f"{'-' if means[k] is None else f'{means[k]:.{p}f}':>{w}}" for k, w, p in (
                ("lmvdpe_mm", 7, 2), ("open_loop_mvdpe_mm", 6, 2), ("fit_mm", 7, 3),
                ("fit_tip_mm", 7, 2), ("converged_fit_mm", 7, 3),
                ("converged_fit_tip_mm", 7, 2))))
    if not results:
        ap.error(f"{args.dir}: no CCMINN learning session that reached application mode")
    print("fit: the final model's mean |error| on the pulled tendons of the pairs that trained "
          "it, mm of cable; x s/2D: at the tip; conv.: after the L-BFGS fit (not FTRL)")
    write_json(args.json, {
        "benchmark": "learning_floor", "machine": machine_info(), "dir": str(args.dir),
        "lbfgs_iterations": args.lbfgs_iterations, "experiments": results,
        "wall_s": time.monotonic() - t0})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
