"""Run log: one CSV row per tick, written by a background thread.

The loop fills a :class:`TickRecord` (a preallocated row with named views) and hands it to
:meth:`RunLog.put`, which copies it into a preallocated ring and returns at once: no allocation,
no lock, no waiting. When the ring is full the row is dropped and counted (:attr:`RunLog.dropped`).
The writer thread drains the ring every ``write_interval_s`` (0.25 s), appends whole rows to the
file with ``os.write`` (so the file only ever holds complete rows, and a crash of the process
loses only what was not yet drained), and calls ``os.fsync`` at least every
``fsync_interval_s`` (0.5 s), so even a crash of the machine loses at most the last second.
:meth:`RunLog.close` drains, fsyncs and closes.

CSV columns (header row first; units in the names; NaN written as ``nan``):

==================================  ==========================================================
``t_s``                             tick time, s (loop clock: monotonic, or the lockstep clock)
``desired_x_mm, desired_y_mm``      desired tip in B
``measured_x_mm .. measured_z_mm``  newest tracker tip in B (NaN when missing)
``filtered_x_mm .. filtered_z_mm``  Kalman estimate in B at t_s
``true_x_mm .. true_z_mm``          simulated true tip in B (NaN on the real rig)
``cmd_p1_mm .. cmd_p4_mm``          commanded module positions after the safety filter
``act_p1_mm .. act_p4_mm``          actual module positions from the encoders
``mode``                            ``learning`` / ``application`` (learning.monitor.Mode),
                                    else the code as a number
``weights_version``                 version of the model weights in use
``lateness_us``                     tick start lateness, microseconds
``corr_l1_mm .. corr_l4_mm``        closed-loop mode: cable-length correction added to the
                                    model's output (NaN without it; ``controller.loop.feedback``)
``traj_t_s``                        trajectory clock, s: ``t_s`` less the time a learning
                                    loop's start was held for its update
                                    (``learning.hold_for_update``); trajectory point k is due
                                    at traj_t_s = k * the point spacing
==================================  ==========================================================

Logs written before the correction columns existed are still read (those columns are NaN), and
logs without ``traj_t_s`` (no hold then) read it as ``t_s``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from controller.modes import Mode
from firmware_bridge.file_writer import CsvRingWriter

__all__ = [
    "COLUMNS",
    "DEFAULT_CAPACITY",
    "RunLog",
    "RunLogError",
    "TickRecord",
    "read_run_log",
]

COLUMNS: tuple[str, ...] = (
    "t_s",
    "desired_x_mm", "desired_y_mm",
    "measured_x_mm", "measured_y_mm", "measured_z_mm",
    "filtered_x_mm", "filtered_y_mm", "filtered_z_mm",
    "true_x_mm", "true_y_mm", "true_z_mm",
    "cmd_p1_mm", "cmd_p2_mm", "cmd_p3_mm", "cmd_p4_mm",
    "act_p1_mm", "act_p2_mm", "act_p3_mm", "act_p4_mm",
    "mode", "weights_version", "lateness_us",
    "corr_l1_mm", "corr_l2_mm", "corr_l3_mm", "corr_l4_mm",
    "traj_t_s",
)
NCOLS = len(COLUMNS)
_OLD_NCOLS = COLUMNS.index("corr_l1_mm")  # logs before the correction columns
_NO_TRAJ_NCOLS = COLUMNS.index("traj_t_s")  # logs before the trajectory clock column
_MODE_COL = COLUMNS.index("mode")
DEFAULT_CAPACITY = 4096  # rows: 8 s at 500 Hz, far more than one write interval
# act_p*_mm to 1 nm: the encoders' own resolution (a count is ~0.06 um), so that a row can be
# matched with the simulator's truth log by its encoder counts (simulator.truth_log)
_ROW_FMT = ",".join(["%.6f"] + ["%.4f"] * 15 + ["%.6f"] * 4 + ["%s", "%.0f", "%.1f"]
                    + ["%.4f"] * 4 + ["%.6f"]) + "\n"
_MODE_NAMES = {float(m.value): m.name.lower() for m in Mode}


class RunLogError(RuntimeError):
    """The run log cannot be created, is used after close, or a row is malformed."""


class TickRecord:
    """One preallocated row (``row``, float64) with named views to fill it in place."""

    def __init__(self) -> None:
        self.row = np.full(NCOLS, math.nan)
        r = self.row
        self.desired = r[1:3]
        self.measured = r[3:6]
        self.filtered = r[6:9]
        self.true = r[9:12]
        self.commanded = r[12:16]
        self.actual = r[16:20]
        self.correction = r[23:27]

    def set_scalars(self, t_s: float, mode: int, weights_version: int,
                    lateness_us: float, traj_t_s: float | None = None) -> None:
        """Set time (s), mode code, weights version, lateness (us) and the trajectory clock
        (s; ``t_s`` when not given)."""
        r = self.row
        r[0] = t_s
        r[27] = t_s if traj_t_s is None else traj_t_s
        r[20] = mode
        r[21] = weights_version
        r[22] = lateness_us


class RunLog(CsvRingWriter):
    """CSV run log fed through a lock-free ring by the loop thread, written by its own thread.

    The file must not exist (one file per run). ``capacity`` is the ring size in rows. One
    thread (the loop's) may call :meth:`put`; the ring is single-producer, single-consumer.
    """

    what = "run log"
    error_type = RunLogError

    def __init__(self, path: str | Path, capacity: int = DEFAULT_CAPACITY, *,
                 write_interval_s: float = 0.25, fsync_interval_s: float = 0.5) -> None:
        self._open_csv(path, COLUMNS, _ROW_FMT, capacity, write_interval_s, fsync_interval_s)
        self._start("run-log-writer")

    def put(self, record: TickRecord | np.ndarray) -> bool:
        """Copy one row (a TickRecord or a (NCOLS,) array) into the ring; False when dropped
        (ring full, counted). Never blocks, never allocates."""
        # the base's put called directly: super() would build an object on every tick
        return CsvRingWriter.put(self, record.row if isinstance(record, TickRecord) else record)

    def _format(self, vals: list[float]) -> str:
        mode = vals[_MODE_COL]
        vals[_MODE_COL] = _MODE_NAMES.get(mode, "nan" if mode != mode else f"{mode:g}")
        return _ROW_FMT % tuple(vals)


def read_run_log(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of a run log: float arrays, ``mode`` as str. A last line without its newline
    (a crash during a write) is left out."""
    text = Path(path).read_text()
    lines = text.split("\n")
    if lines and lines[0] == ",".join(COLUMNS):
        ncols = NCOLS
    elif lines and lines[0] == ",".join(COLUMNS[:_NO_TRAJ_NCOLS]):
        ncols = _NO_TRAJ_NCOLS
    elif lines and lines[0] == ",".join(COLUMNS[:_OLD_NCOLS]):
        ncols = _OLD_NCOLS
    else:
        raise RunLogError(f"{path}: not a run log (header {lines[0][:60]!r})")
    rows = [ln.split(",") for ln in lines[1:-1]]  # the last piece is "" or a partial line
    for k, r in enumerate(rows):
        if len(r) != ncols:
            raise RunLogError(f"{path}: row {k + 1} has {len(r)} fields, expected {ncols}")
    out: dict[str, np.ndarray] = {}
    for c, name in enumerate(COLUMNS):
        if c >= ncols:
            out[name] = out["t_s"].copy() if name == "traj_t_s" else np.full(len(rows), math.nan)
            continue
        vals = [r[c] for r in rows]
        out[name] = np.array(vals, dtype=str if c == _MODE_COL else float)
    return out
