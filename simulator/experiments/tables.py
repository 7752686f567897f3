"""The paper's table columns from session summaries, and their means over repeats.

Per session (``summary.json`` of ``tdcr run``; loops' metrics are the quality monitor's: x-y
distance between each desired point and the Kalman-filtered measured tip at the point's time):

* learning loops: loops that began in learning mode; the first is F..., the last (the one whose
  end switched to application mode, or the last run) is L...;
* the open-loop run: the loops run wholly in application mode after learning (the model
  frozen): ``mvdpe_mm``, ``rmvdpe_pct``, ``maxvdpe_mm``, ``rmaxvdpe_pct`` (their mean);
* ``loops_to_threshold``: the 1-based learning loop whose RMVDPE first fell below the
  threshold, of the loops the excitation left alone (None if none did); ``loops_learning``: how
  many loops ran in learning mode.

An excited first loop (``controller.excitation``: its setpoints were moved off the path) is
not the model's feed-forward tracking of the path, so its F... columns are the model's own
miss there, the tip against the setpoint it was given (``model_mvdpe_mm``, the loop summary's);
the tip against the path is kept as ``fmvdpe_path_mm``. In an unexcited loop the two are equal.

A cell of the results is the mean over the repeats that produced a value, with every repeat's
row kept under ``repeats`` and the count under ``n``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from controller.records import model_loop

__all__ = ["LOAD_COLUMNS", "OPEN_LOOP_COLUMNS", "mean_cell", "mean_over", "session_row"]

OPEN_LOOP_COLUMNS = ("mvdpe_mm", "rmvdpe_pct", "maxvdpe_mm", "rmaxvdpe_pct")
LOAD_COLUMNS = ("fmvdpe_mm", "frmvdpe_pct", "fmaxvdpe_mm", "frmaxvdpe_pct", "lmvdpe_mm",
                "lrmvdpe_pct", "lmaxvdpe_mm", "lrmaxvdpe_pct", "reduction_pct")


def _rmax(loop: Mapping[str, Any], length_mm: float) -> float:
    return 100.0 * loop["max_vdpe_mm"] / length_mm


def session_row(summary: Mapping[str, Any], threshold_pct: float = 1.0) -> dict[str, Any]:
    """The paper's columns of one session (NaN where the session has no such loop)."""
    s = float(summary.get("length_mm") or 200.0)
    loops = summary.get("loops", [])
    learn = [r for r in loops if r["mode_before"] == "LEARNING"]
    app = [r for r in loops if r["mode_before"] == "APPLICATION"]
    nan = math.nan
    row: dict[str, Any] = dict.fromkeys(LOAD_COLUMNS + OPEN_LOOP_COLUMNS, nan)
    if learn:
        f, last = model_loop(learn[0]), learn[-1]  # an excited first loop: the model's miss
        row.update(fmvdpe_mm=f["mvdpe_mm"], frmvdpe_pct=f["rmvdpe_pct"],
                   fmaxvdpe_mm=f["max_vdpe_mm"], frmaxvdpe_pct=_rmax(f, s),
                   fmvdpe_path_mm=learn[0]["mvdpe_mm"],
                   lmvdpe_mm=last["mvdpe_mm"], lrmvdpe_pct=last["rmvdpe_pct"],
                   lmaxvdpe_mm=last["max_vdpe_mm"], lrmaxvdpe_pct=_rmax(last, s))
        if f["rmvdpe_pct"] > 0:
            row["reduction_pct"] = 100.0 * (1.0 - last["rmvdpe_pct"] / f["rmvdpe_pct"])
    if app:
        row.update(mvdpe_mm=float(np.mean([r["mvdpe_mm"] for r in app])),
                   rmvdpe_pct=float(np.mean([r["rmvdpe_pct"] for r in app])),
                   maxvdpe_mm=float(np.mean([r["max_vdpe_mm"] for r in app])),
                   rmaxvdpe_pct=float(np.mean([_rmax(r, s) for r in app])))
    below = [i + 1 for i, r in enumerate(learn)
             if r["rmvdpe_pct"] < threshold_pct and not r.get("excited")]
    row["loops_to_threshold"] = below[0] if below else None
    row["loops_learning"] = len(learn)
    row["application_reached"] = bool(summary.get("application_mode_reached"))
    row["stop"] = summary.get("stop", {}).get("text", "")
    row["per_loop_mvdpe_mm"] = [r["mvdpe_mm"] for r in loops]
    row["per_loop_rmvdpe_pct"] = [r["rmvdpe_pct"] for r in loops]
    return row


def _mean(values: Iterable[Any]) -> float | None:
    vals = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    return float(np.mean(vals)) if vals else None


def mean_cell(rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> dict[str, Any]:
    """Mean of ``columns`` over the repeats' rows (None where no repeat has a value)."""
    cell: dict[str, Any] = {c: _mean(r.get(c) for r in rows) for c in columns}
    if "loops_to_threshold" in columns:
        reached = [r["loops_to_threshold"] for r in rows if r.get("loops_to_threshold")]
        cell["loops_to_threshold_max"] = max(reached) if reached else None
        cell["threshold_reached"] = f"{len(reached)}/{len(rows)}"
    cell["n"] = len(rows)
    cell["repeats"] = [dict(r) for r in rows]
    return cell


def mean_over(cells: Iterable[Mapping[str, Any]], columns: Sequence[str]) -> dict[str, Any]:
    """The paper's "mean value on N trajectories" of cells (means of the cells' means)."""
    cells = list(cells)
    out: dict[str, Any] = {c: _mean(cell.get(c) for cell in cells) for c in columns}
    f, last = out.get("frmvdpe_pct"), out.get("lrmvdpe_pct")
    if "reduction_pct" in out and f and last is not None:
        out["reduction_pct"] = 100.0 * (1.0 - last / f)
    return out
