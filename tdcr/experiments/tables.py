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

An excited first loop (``controller.learning.excitation``: its setpoints were moved off the path) is
not the model's feed-forward tracking of the path, so its F... columns are the model's own
miss there, the tip against the setpoint it was given (``model_mvdpe_mm``, the loop summary's);
the tip against the path is kept as ``fmvdpe_path_mm``. In an unexcited loop the two are equal.

Beside each of ``mvdpe_mm``, ``maxvdpe_mm``, ``lmvdpe_mm``, ``lmaxvdpe_mm`` (and the closed
loop's) is its ``true_...`` column (:data:`TRUE_OF`): the same figure of the same loops, with
the simulator's true tip (frame B) in place of the filtered tracker measurement, from the
session's truth log joined afterwards (:func:`tdcr.experiments.sessions.join_truth`). A
true figure is None ("n/a") where the run has no truth log (a real rig) or a loop's join
misses a point the tracker figure has; never a figure over fewer points than the tracker's.

A cell of the results is the mean over the repeats that produced a value, with every repeat's
row kept under ``repeats`` and the count under ``n`` (``n_true``: of them, joined with a
truth log); a true mean is None unless every repeat with the tracker figure has the true one.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from tdcr.runs import model_loop

__all__ = ["LOAD_COLUMNS", "OPEN_LOOP_COLUMNS", "TRACKER_OF", "TRUE_OF", "loop_true",
           "mean_cell", "mean_over", "session_row", "with_true"]

#: a tracker column -> the same figure on the true tip
TRUE_OF: dict[str, str] = {c: f"true_{c}" for c in (
    "mvdpe_mm", "maxvdpe_mm", "lmvdpe_mm", "lmaxvdpe_mm", "first_loop_mvdpe_mm",
    "feedforward_mvdpe_mm", "feedforward_maxvdpe_mm")}
TRACKER_OF: dict[str, str] = {v: k for k, v in TRUE_OF.items()}


def with_true(columns: Sequence[str]) -> tuple[str, ...]:
    """``columns`` with each one's true column (:data:`TRUE_OF`) right after it."""
    return tuple(x for c in columns for x in ((c, TRUE_OF[c]) if c in TRUE_OF else (c,)))


OPEN_LOOP_COLUMNS = with_true(("mvdpe_mm", "rmvdpe_pct", "maxvdpe_mm", "rmaxvdpe_pct"))
LOAD_COLUMNS = with_true(("fmvdpe_mm", "frmvdpe_pct", "fmaxvdpe_mm", "frmaxvdpe_pct",
                          "lmvdpe_mm", "lrmvdpe_pct", "lmaxvdpe_mm", "lrmaxvdpe_pct",
                          "reduction_pct"))


def loop_true(truth: Mapping[str, Any] | None, index: int) -> dict[str, float] | None:
    """Loop ``index`` (0-based) of a session's truth join (``truth_figures``): its
    ``true_mvdpe_mm`` and ``true_max_vdpe_mm``, or None when there is no join or it misses
    a point the tracker figure has."""
    if truth is None or index >= len(truth.get("loops", ())):
        return None
    lp = truth["loops"][index]
    if lp.get("true_points", 0) < lp.get("points", 1) or not lp.get("points", 1):
        return None
    return {"true_mvdpe_mm": lp["true_mvdpe_mm"], "true_max_vdpe_mm": lp["true_max_vdpe_mm"]}


def _true_mean(truth: Mapping[str, Any] | None, indices: Sequence[int], key: str
               ) -> float | None:
    vals = [loop_true(truth, i) for i in indices]
    if not vals or any(v is None for v in vals):
        return None
    return float(np.mean([v[key] for v in vals]))


def _rmax(loop: Mapping[str, Any], length_mm: float) -> float:
    return 100.0 * loop["max_vdpe_mm"] / length_mm


def session_row(summary: Mapping[str, Any], threshold_pct: float = 1.0,
                truth: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The paper's columns of one session (NaN where the session has no such loop), and
    their true ones from ``truth`` (the session's ``truth_figures``; None: "n/a")."""
    s = float(summary.get("length_mm") or 200.0)
    loops = summary.get("loops", [])
    learn_i = [i for i, r in enumerate(loops) if r["mode_before"] == "LEARNING"]
    app_i = [i for i, r in enumerate(loops) if r["mode_before"] == "APPLICATION"]
    learn = [loops[i] for i in learn_i]
    app = [loops[i] for i in app_i]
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
        row.update(true_lmvdpe_mm=_true_mean(truth, learn_i[-1:], "true_mvdpe_mm"),
                   true_lmaxvdpe_mm=_true_mean(truth, learn_i[-1:], "true_max_vdpe_mm"))
    if app:
        row.update(mvdpe_mm=float(np.mean([r["mvdpe_mm"] for r in app])),
                   rmvdpe_pct=float(np.mean([r["rmvdpe_pct"] for r in app])),
                   maxvdpe_mm=float(np.mean([r["max_vdpe_mm"] for r in app])),
                   rmaxvdpe_pct=float(np.mean([_rmax(r, s) for r in app])),
                   true_mvdpe_mm=_true_mean(truth, app_i, "true_mvdpe_mm"),
                   true_maxvdpe_mm=_true_mean(truth, app_i, "true_max_vdpe_mm"))
    below = [i + 1 for i, r in enumerate(learn)
             if r["rmvdpe_pct"] < threshold_pct and not r.get("excited")]
    row["loops_to_threshold"] = below[0] if below else None
    row["loops_learning"] = len(learn)
    row["application_reached"] = bool(summary.get("application_mode_reached"))
    row["stop"] = summary.get("stop", {}).get("text", "")
    row["per_loop_mvdpe_mm"] = [r["mvdpe_mm"] for r in loops]
    row["per_loop_rmvdpe_pct"] = [r["rmvdpe_pct"] for r in loops]
    row["truth_joined"] = truth is not None
    row["per_loop_true_mvdpe_mm"] = [(t or {}).get("true_mvdpe_mm") for t in
                                     (loop_true(truth, i) for i in range(len(loops)))]
    if truth is None:  # no truth log: every true figure is "n/a", none made up
        row.update((TRUE_OF[c], None) for c in TRUE_OF if TRUE_OF[c] in row)
    return row


def _mean(values: Iterable[Any]) -> float | None:
    vals = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    return float(np.mean(vals)) if vals else None


def _finite(v: Any) -> bool:
    return v is not None and math.isfinite(float(v))


def _column_mean(items: Sequence[Mapping[str, Any]], c: str) -> float | None:
    """Mean of column ``c`` over ``items``; a true column's only when every item with the
    tracker figure has the true one too (else None: a mean over fewer is not the same)."""
    if c in TRACKER_OF and any(_finite(r.get(TRACKER_OF[c])) and not _finite(r.get(c))
                               for r in items):
        return None
    return _mean(r.get(c) for r in items)


def mean_cell(rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> dict[str, Any]:
    """Mean of ``columns`` over the repeats' rows (None where no repeat has a value)."""
    cell: dict[str, Any] = {c: _column_mean(rows, c) for c in columns}
    if "loops_to_threshold" in columns:
        reached = [r["loops_to_threshold"] for r in rows if r.get("loops_to_threshold")]
        cell["loops_to_threshold_max"] = max(reached) if reached else None
        cell["threshold_reached"] = f"{len(reached)}/{len(rows)}"
    cell["n"] = len(rows)
    cell["n_true"] = sum(1 for r in rows if r.get("truth_joined"))
    cell["repeats"] = [dict(r) for r in rows]
    return cell


def mean_over(cells: Iterable[Mapping[str, Any]], columns: Sequence[str]) -> dict[str, Any]:
    """The paper's "mean value on N trajectories" of cells (means of the cells' means)."""
    cells = list(cells)
    out: dict[str, Any] = {c: _column_mean(cells, c) for c in columns}
    f, last = out.get("frmvdpe_pct"), out.get("lrmvdpe_pct")
    if "reduction_pct" in out and f and last is not None:
        out["reduction_pct"] = 100.0 * (1.0 - last / f)
    return out
