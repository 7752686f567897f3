"""Truth log of the emulated rig: what only the simulator knows, one CSV row per SYNC.

``tdcr sim --truth-log PATH`` writes it; the controller never reads it (it has no way to: the
file belongs to the simulator's process). A report joins it with a run log afterwards
(:func:`true_tips_for_run_log`) by the modules' encoder positions, which both sides record:
the drives report them in their TPDOs, and the run log keeps them as ``act_p*_mm``.

CSV columns (header row first; written through the ring of
:class:`firmware_bridge.file_writer.CsvRingWriter`, fsynced every 0.5 s, so a crash loses at most
the last second and the file never holds half a row):

==================================  ==========================================================
``t_s``                             simulated time of the SYNC, s
``sync``                            SYNCs received so far (1 for the first)
``enc_p1 .. enc_p4``                encoder counts the drives report for this SYNC
``tip_x_mm .. tip_z_mm``            true tip in frame B
``marker_x_mm .. marker_z_mm``      true marker origin in the tracker frame T (no noise)
``tension_1_n .. tension_4_n``      tendon tensions of the last plant solve, N
==================================  ==========================================================
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from controller.records.run_log import read_run_log
from controller.rig_config import RigConfig
from controller.trajectories import summary_trajectory
from firmware_bridge.file_writer import CsvRingWriter

__all__ = ["COLUMNS", "TruthLog", "TruthLogError", "loop_errors_xy", "read_truth_log",
           "true_tips_for_run_log", "truth_figures", "truth_rows_for_run_log"]

COLUMNS: tuple[str, ...] = (
    "t_s", "sync",
    "enc_p1", "enc_p2", "enc_p3", "enc_p4",
    "tip_x_mm", "tip_y_mm", "tip_z_mm",
    "marker_x_mm", "marker_y_mm", "marker_z_mm",
    "tension_1_n", "tension_2_n", "tension_3_n", "tension_4_n",
)
_ROW_FMT = ",".join(["%.6f", "%.0f"] + ["%.0f"] * 4 + ["%.5f"] * 6 + ["%.4f"] * 4) + "\n"


class TruthLogError(RuntimeError):
    """The truth log cannot be created or read."""


class TruthLog(CsvRingWriter):
    """The simulator's truth file (see the module doc); :meth:`record` once per SYNC."""

    what = "truth log"
    error_type = TruthLogError

    def __init__(self, path: str | Path, capacity: int = 4096) -> None:
        self._open_csv(path, COLUMNS, _ROW_FMT, capacity, 0.25, 0.5)
        self._row = np.full(len(COLUMNS), math.nan)
        self._start("truth-log-writer")

    def record(self, t_s: float, sync: int, encoder_counts: np.ndarray, tip_B_mm: np.ndarray,
               marker_T_mm: np.ndarray, tensions_n: np.ndarray) -> bool:
        """One SYNC's truth (time s, SYNC count, counts (4,), tip in B (3,) mm, marker in T
        (3,) mm, tensions (4,) N); False when the ring was full (counted in ``dropped``)."""
        r = self._row
        r[0] = t_s
        r[1] = sync
        r[2:6] = encoder_counts
        r[6:9] = tip_B_mm
        r[9:12] = marker_T_mm
        r[12:16] = tensions_n
        return self.put(r)


def read_truth_log(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of a truth log as float arrays; a last line without its newline is left out."""
    text = Path(path).read_text()
    lines = text.split("\n")
    if not lines or lines[0] != ",".join(COLUMNS):
        raise TruthLogError(f"{path}: not a truth log (header {lines[0][:60]!r})")
    rows = [ln.split(",") for ln in lines[1:-1]]
    for k, r in enumerate(rows):
        if len(r) != len(COLUMNS):
            raise TruthLogError(f"{path}: row {k + 1} has {len(r)} fields, "
                                f"expected {len(COLUMNS)}")
    data = np.array(rows, dtype=float).reshape(len(rows), len(COLUMNS))
    return {name: data[:, c] for c, name in enumerate(COLUMNS)}


def truth_rows_for_run_log(run_log: dict[str, np.ndarray], truth: dict[str, np.ndarray],
                           counts_per_mm: float) -> np.ndarray:
    """For each of a run log's N rows the index of its truth row (SYNC), -1 where none fits.

    Rows are matched by the encoder counts both logs hold (the run log's ``act_p*_mm`` times
    ``counts_per_mm``, rounded), in order: a run-log row takes the truth row after the last
    match when its counts are the same, else the last match again when those are (the robot
    holds still and the run log has more rows of it), else the first truth row after the last
    match with its counts."""
    act = np.column_stack([run_log[f"act_p{i}_mm"] for i in range(1, 5)])
    keys_rl = np.rint(act * counts_per_mm).tolist()
    enc = np.column_stack([truth[f"enc_p{i}"] for i in range(1, 5)]).tolist()
    where: dict[tuple[float, ...], list[int]] = {}
    for j, row in enumerate(enc):
        where.setdefault(tuple(row), []).append(j)
    out = np.full(len(keys_rl), -1, dtype=np.int64)
    last = -1
    for i, key in enumerate(keys_rl):
        if last + 1 < len(enc) and enc[last + 1] == key:
            last += 1
        elif not (last >= 0 and enc[last] == key):
            rows = where.get(tuple(key), [])
            k = int(np.searchsorted(rows, last + 1))  # the first such SYNC after the last match
            if k == len(rows):
                continue  # none (or NaN counts: NaN equals nothing)
            last = rows[k]
        out[i] = last
    return out


def true_tips_for_run_log(run_log: dict[str, np.ndarray], truth: dict[str, np.ndarray],
                          counts_per_mm: float) -> np.ndarray:
    """The true tip in B (N, 3) mm for each of a run log's N rows, NaN where no truth row fits
    (:func:`truth_rows_for_run_log`)."""
    rows = truth_rows_for_run_log(run_log, truth, counts_per_mm)
    tips = np.column_stack([truth["tip_x_mm"], truth["tip_y_mm"], truth["tip_z_mm"]])
    out = np.full((len(rows), 3), math.nan)
    out[rows >= 0] = tips[rows[rows >= 0]]
    return out


def loop_errors_xy(run_log: dict[str, np.ndarray], tips_xy: np.ndarray, points: np.ndarray,
                   loop_period_s: float, loops: int) -> np.ndarray:
    """Per loop, the x-y distance (mm) of ``tips_xy`` (N, 2), one per run-log row, from each
    trajectory point ``points`` (P, 2) in B: (loops, P), NaN where the run log has no row.

    The samples are the controller's own: point n of the run (loop n // P) is taken at the
    first row whose trajectory clock ``traj_t_s`` reaches n * loop_period_s / P, the tick that
    recorded it. With the run log's filtered tip this gives the summary's MVDPE of every loop;
    with the true tip (:func:`true_tips_for_run_log`) the robot's own error."""
    n_pts = len(points)
    clock = run_log["traj_t_s"]
    due = np.arange(loops * n_pts) * (loop_period_s / n_pts)
    rows = np.searchsorted(clock, due - 1e-9)  # the first row at or after each due time
    out = np.full(loops * n_pts, math.nan)
    ok = rows < len(clock)
    d = tips_xy[rows[ok]] - np.tile(points, (loops, 1))[ok]
    out[ok] = np.hypot(d[:, 0], d[:, 1])
    return out.reshape(loops, n_pts)


def truth_figures(run_dir: str | Path, truth_path: str | Path, rig: RigConfig
                  ) -> dict[str, object]:
    """Per loop of the run in ``run_dir`` (its run log and summary), the tracker-measured and
    the true x-y errors (mm) at the trajectory points, JSON-ready: ``loops`` (one object per
    loop: ``mvdpe_mm`` and ``max_vdpe_mm`` of the filtered tip, as the summary has them,
    ``true_mvdpe_mm`` and ``true_max_vdpe_mm`` of the true tip, ``points`` and
    ``true_points`` the trajectory points each is over: fewer true ones when some rows had no
    truth), and ``matched`` (the share of run-log rows the truth log explains)."""
    run_dir = Path(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    run_log = read_run_log(run_dir / "run_log.csv")
    tips = true_tips_for_run_log(run_log, read_truth_log(truth_path), rig.drives.counts_per_mm)
    traj = summary_trajectory(summary)
    points = traj.points
    n_loops = len(summary["loops"])
    filtered = np.column_stack([run_log["filtered_x_mm"], run_log["filtered_y_mm"]])
    if traj.closed:
        est = loop_errors_xy(run_log, filtered, points, summary["loop_period_s"], n_loops)
        true = loop_errors_xy(run_log, tips[:, :2], points, summary["loop_period_s"], n_loops)
    else:  # an open path, once: its segments of the pool's worth of points (the last shorter)
        seg = int(summary["segment_points"])
        n_seg = -(-len(points) // seg)
        est, true = (np.full((n_seg, seg), math.nan) for _ in range(2))
        est.flat[:len(points)] = loop_errors_xy(run_log, filtered, points,
                                                summary["loop_period_s"], 1)[0]
        true.flat[:len(points)] = loop_errors_xy(run_log, tips[:, :2], points,
                                                 summary["loop_period_s"], 1)[0]

    def stat(fn, row: np.ndarray) -> float:
        return float(fn(row)) if np.isfinite(row).any() else math.nan

    loops = [{"loop": i + 1, "mvdpe_mm": stat(np.nanmean, est[i]),
              "max_vdpe_mm": stat(np.nanmax, est[i]),
              "true_mvdpe_mm": stat(np.nanmean, true[i]),
              "true_max_vdpe_mm": stat(np.nanmax, true[i]),
              "points": int(np.isfinite(est[i]).sum()),
              "true_points": int(np.isfinite(true[i]).sum())} for i in range(n_loops)]
    return {"loops": loops, "matched": float(np.isfinite(tips[:, 0]).mean()) if len(tips) else 0.0}
