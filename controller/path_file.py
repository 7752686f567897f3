"""A lab's own path from a file: ``tdcr run --trajectory my_path.csv`` (or ``.json``).

The file lists desired tip points in frame B (mm) of one closed loop, which the run repeats
like a built-in shape, or of an open path, which the run follows once. CSV: ``#`` comment lines
anywhere, then a header naming the columns (any order): ``x_mm`` and ``y_mm`` (required),
``z_mm`` (optional, checked only for being a number: z follows from the robot) and ``t_s``
(optional: the time of each point from the start of the loop, strictly increasing; the last row
may repeat the first point to give the loop's period). A ``# path: open`` comment marks an open
path (the default is closed). JSON: ``{"points": [[x, y], ...] or [{"x_mm": .., "y_mm": ..,
"t_s": ..}, ...], "closed": true}``.

Without ``t_s`` the loop is resampled to ``n_points`` points at constant tip speed along the
polyline (the built-in shapes' rule) and takes ``loop_period_s``; with ``t_s`` it keeps the
file's timing (``n_points`` points uniform in time, the speed profile as written).

An open path has no loop to repeat: it is resampled to a point every ``OPEN_SAMPLE_PERIOD_S``
(the built-in loops' 0.2 s), at ``OPEN_SPEED_MM_S`` along the polyline without ``t_s``, in its
own timing with it; its first point is the first row and its last the last. The run's online
learning judges it by the pool's worth of points (``controller.loop.control_loop``).

Refused, each with a one-line message naming the file, the line and the column (JSON: the
point's index): a malformed file, a point outside ``safety.workspace_radius_mm``, and a path
whose constant-curvature tendon rates exceed ``safety.tendon_rate_mm_s`` or whose tendon
accelerations exceed ``drives.max_accel_mm_s2`` at its timing (the robot could not follow it:
the safety filter would only rate-limit it off the path).
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controller.rig_config import RigConfig
from controller.trajectories import (
    DEFAULT_LOOP_PERIOD_S,
    Trajectory,
    TrajectoryError,
    resample_closed,
)

__all__ = ["OPEN_SAMPLE_PERIOD_S", "OPEN_SPEED_MM_S", "PATH_SUFFIXES", "PathFileError",
           "is_path_file", "load_path"]

PATH_SUFFIXES = (".csv", ".json")
#: an open path's time between two points (s): the built-in loops' (100 points in 20 s)
OPEN_SAMPLE_PERIOD_S = DEFAULT_LOOP_PERIOD_S / 100
#: an open path's tip speed without its own timing (mm/s): about the default circle's
OPEN_SPEED_MM_S = 20.0
_COLUMNS = ("x_mm", "y_mm", "z_mm", "t_s")


class PathFileError(TrajectoryError):
    """A path file that cannot be used; the message names the file, line and column."""


@dataclass(frozen=True)
class _Row:
    line: int  # 1-based line of the file (JSON: the point's index, 0-based)
    x: float
    y: float
    t: float  # NaN without timing


def is_path_file(name: str) -> bool:
    """True when ``--trajectory`` names a file (by its suffix) rather than a built-in shape."""
    return Path(name).suffix.lower() in PATH_SUFFIXES


def load_path(path: str | Path, rig: RigConfig, *, n_points: int = 100,
              loop_period_s: float | None = None) -> Trajectory:
    """The closed loop of the file at ``path`` as a trajectory of ``n_points`` points (an open
    path: a point every ``OPEN_SAMPLE_PERIOD_S``), checked against the rig's workspace and rate
    limits. ``loop_period_s`` (s) is for a closed file without timing (default 20 s); a timed
    file keeps its own and refuses another one, and so does an open path."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise PathFileError(f"{p}: cannot read the path file: {exc.strerror or exc}") from exc
    rows, closed = (_parse_json if p.suffix.lower() == ".json" else _parse_csv)(p, text)
    if len(rows) < (3 if closed else 2):
        raise PathFileError(f"{p}: {len(rows)} point(s); {'a closed' if closed else 'an open'}"
                            f" path needs at least {3 if closed else 2}")
    _check_workspace(p, rows, rig.safety.workspace_radius_mm)
    timed = not math.isnan(rows[0].t)
    if not closed:
        if loop_period_s is not None:
            raise PathFileError(f"{p}: an open path has no loop period; leave out "
                                "--loop-period-s (a t_s column gives it its own timing)")
        pts, period = _resample_open(p, rows, timed)
        traj = Trajectory(p.stem, pts, period, closed=False)
        _check_rates(p, rows, traj, rig)
        return traj
    if timed:
        if loop_period_s is not None:
            raise PathFileError(f"{p}: the file has its own timing (t_s); leave out "
                                "--loop-period-s")
        pts, period = _resample_timed(p, rows, n_points)
    else:
        xy = np.array([(r.x, r.y) for r in rows])
        if np.allclose(xy[0], xy[-1]):
            xy = xy[:-1]  # the closing point written out
        pts = resample_closed(xy, n_points)
        period = DEFAULT_LOOP_PERIOD_S if loop_period_s is None else float(loop_period_s)
    traj = Trajectory(p.stem, pts, period)
    _check_rates(p, rows, traj, rig)
    return traj


# ---------------------------------------------------------------------------------------------
# parsing


def _number(p: Path, line: int, col: int, name: str, text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise PathFileError(f"{p}: line {line}, column {col} ({name}): {text.strip()!r} is not "
                            "a number") from None
    if not math.isfinite(v):
        raise PathFileError(f"{p}: line {line}, column {col} ({name}): {text.strip()!r} is not "
                            "finite")
    return v


def _parse_csv(p: Path, text: str) -> tuple[list[_Row], bool]:
    closed = True
    header: list[str] | None = None
    rows: list[_Row] = []
    for line, raw in enumerate(io.StringIO(text), start=1):
        stripped = raw.strip()
        if not stripped:
            continue
        if stripped.startswith("#"):
            words = stripped[1:].replace(":", " ").split()
            if len(words) >= 2 and words[0].lower() == "path":
                if words[1].lower() not in ("open", "closed"):
                    raise PathFileError(f"{p}: line {line}: '# path:' must be open or closed, "
                                        f"got {words[1]!r}")
                closed = words[1].lower() == "closed"
            continue
        cells = next(csv.reader([stripped]))
        if header is None:
            header = [c.strip() for c in cells]
            for col, name in enumerate(header, start=1):
                if name not in _COLUMNS:
                    raise PathFileError(f"{p}: line {line}, column {col}: unknown column "
                                        f"{name!r}; the header names x_mm, y_mm and optionally "
                                        "z_mm, t_s")
            for need in ("x_mm", "y_mm"):
                if need not in header:
                    raise PathFileError(f"{p}: line {line}: the header has no {need} column")
            if len(set(header)) != len(header):
                raise PathFileError(f"{p}: line {line}: a column is named twice")
            continue
        if len(cells) != len(header):
            raise PathFileError(f"{p}: line {line}, column {min(len(cells), len(header)) + 1}: "
                                f"{len(cells)} value(s), the header has {len(header)}")
        vals = {name: _number(p, line, col, name, cell)
                for col, (name, cell) in enumerate(zip(header, cells, strict=True), start=1)}
        rows.append(_Row(line, vals["x_mm"], vals["y_mm"], vals.get("t_s", math.nan)))
    if header is None:
        raise PathFileError(f"{p}: no header line (x_mm,y_mm[,z_mm][,t_s]) and no points")
    _check_times(p, rows, "line", header.index("t_s") + 1 if "t_s" in header else 0)
    return rows, closed


def _parse_json(p: Path, text: str) -> tuple[list[_Row], bool]:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise PathFileError(f"{p}: line {exc.lineno}, column {exc.colno}: not JSON: "
                            f"{exc.msg}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("points"), list):
        raise PathFileError(f'{p}: expected an object with a "points" list')
    closed = doc.get("closed", True)
    if not isinstance(closed, bool):
        raise PathFileError(f'{p}: "closed" must be true or false, got {closed!r}')
    rows: list[_Row] = []
    for i, item in enumerate(doc["points"]):
        where = f"{p}: point {i}"
        if isinstance(item, list) and len(item) in (2, 3) and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in item):
            x, y, t = float(item[0]), float(item[1]), math.nan
        elif isinstance(item, dict) and {"x_mm", "y_mm"} <= set(item) \
                and set(item) <= set(_COLUMNS):
            try:
                x, y = float(item["x_mm"]), float(item["y_mm"])
                t = float(item["t_s"]) if "t_s" in item else math.nan
            except (TypeError, ValueError):
                raise PathFileError(f"{where}: its values must be numbers: {item!r}") from None
        else:
            raise PathFileError(f"{where}: expected [x_mm, y_mm] or an object with x_mm, y_mm "
                                f"(z_mm, t_s optional), got {item!r}")
        if not (math.isfinite(x) and math.isfinite(y)):
            raise PathFileError(f"{where}: not finite: {item!r}")
        rows.append(_Row(i, x, y, t))
    timed = [not math.isnan(r.t) for r in rows]
    if any(timed) and not all(timed):
        raise PathFileError(f"{p}: point {timed.index(not timed[0])}: t_s is given for some "
                            "points only")
    _check_times(p, rows, "point", 0)
    return rows, closed


def _check_times(p: Path, rows: list[_Row], unit: str, col: int) -> None:
    def where(r):
        return (f"{p}: {unit} {r.line}" + (f", column {col} (t_s)" if col else ""))
    if rows and not math.isnan(rows[0].t):
        if rows[0].t != 0.0:
            raise PathFileError(f"{where(rows[0])}: the first point's t_s must be 0, "
                                f"got {rows[0].t:g}")
        for a, b in itertools.pairwise(rows):
            if not b.t > a.t:
                raise PathFileError(f"{where(b)}: t_s = {b.t:g} is not after the point "
                                    f"before it ({a.t:g})")


# ---------------------------------------------------------------------------------------------
# checks and timing


def _check_workspace(p: Path, rows: list[_Row], radius_mm: float) -> None:
    for r in rows:
        dist = math.hypot(r.x, r.y)
        if dist > radius_mm:
            raise PathFileError(f"{p}: line {r.line}: point ({r.x:g}, {r.y:g}) mm is "
                                f"{dist:.1f} mm from the robot's axis, outside "
                                f"safety.workspace_radius_mm = {radius_mm:g}")


def _resample_timed(p: Path, rows: list[_Row], n_points: int) -> tuple[np.ndarray, float]:
    """``n_points`` uniform in time over the loop (the file's speed profile); the period."""
    t = np.array([r.t for r in rows])
    xy = np.array([(r.x, r.y) for r in rows])
    if np.allclose(xy[0], xy[-1]):  # the last row closes the loop: its time is the period
        period = float(t[-1])
        t, xy = t[:-1], xy[:-1]
    else:  # the closing step takes the mean step
        period = float(t[-1] + (t[-1] - t[0]) / (len(t) - 1))
    tc = np.append(t, period)
    xc = np.vstack([xy, xy[:1]])
    ts = np.arange(n_points) * (period / n_points)
    pts = np.column_stack([np.interp(ts, tc, xc[:, 0]), np.interp(ts, tc, xc[:, 1])])
    return pts, period


def _resample_open(p: Path, rows: list[_Row], timed: bool) -> tuple[np.ndarray, float]:
    """An open path's points, one every ``OPEN_SAMPLE_PERIOD_S`` (about: the last one falls on
    the path's end), by its own timing or at ``OPEN_SPEED_MM_S``; and the trajectory's
    ``loop_period_s`` (points x sample period)."""
    xy = np.array([(r.x, r.y) for r in rows])
    if timed:
        clock = np.array([r.t for r in rows])
    else:
        step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        clock = np.concatenate([[0.0], np.cumsum(step)]) / OPEN_SPEED_MM_S
    end = float(clock[-1])
    if end <= 0.0:
        raise PathFileError(f"{p}: the open path has no length (all its points coincide)")
    n = max(2, round(end / OPEN_SAMPLE_PERIOD_S) + 1)
    ts = np.linspace(0.0, end, n)
    pts = np.column_stack([np.interp(ts, clock, xy[:, 0]), np.interp(ts, clock, xy[:, 1])])
    return pts, n * end / (n - 1)


def _check_rates(p: Path, rows: list[_Row], traj: Trajectory, rig: RigConfig) -> None:
    """The constant-curvature tendon rates and accelerations along the path at its timing (a
    closed loop's last point goes on to its first)."""
    # here, not at the top: `tdcr run` checks --trajectory with this module before it imports
    # torch (which controller.kinematics does), so that a bad argument is refused at once
    from controller.kinematics import cable_lengths_from_tip

    s, d = rig.robot.length_mm, rig.robot.tendon_radius_mm
    # (N + 1, 2): the loop closed; an open path's end is held
    pts = np.vstack([traj.points, traj.points[:1] if traj.closed else traj.points[-1:]])
    lengths = cable_lengths_from_tip(pts[:, 0], pts[:, 1], s, d)
    dt = traj.sample_period_s
    rate = np.diff(lengths, axis=0) / dt  # (N, 4) mm/s over each step
    # (N, 4) mm/s^2 at each point: into the step that leaves it, from the step before (a
    # closed loop's point 0 from its last step; an open path starts from rest, and its last
    # step is the hold at its end, rate 0)
    before = rate[-1:] if traj.closed else np.zeros((1, 4))
    acc = np.diff(np.vstack([before, rate]), axis=0) / dt
    raw = np.array([(r.x, r.y) for r in rows])

    def line_near(k: int) -> int:
        q = pts[k % (len(pts) - 1)]
        return rows[int(np.argmin(np.hypot(raw[:, 0] - q[0], raw[:, 1] - q[1])))].line

    worst = np.abs(rate).max(axis=1)
    k = int(np.argmax(worst))
    if worst[k] > rig.safety.tendon_rate_mm_s:
        raise PathFileError(f"{p}: line {line_near(k)}: the tendons would move at "
                            f"{worst[k]:.1f} mm/s there, above safety.tendon_rate_mm_s = "
                            f"{rig.safety.tendon_rate_mm_s:g} (a longer loop period slows it)")
    worst = np.abs(acc).max(axis=1)
    k = int(np.argmax(worst))
    if worst[k] > rig.drives.max_accel_mm_s2:
        raise PathFileError(f"{p}: line {line_near(k)}: the tendons would accelerate at "
                            f"{worst[k]:.0f} mm/s^2 there, above drives.max_accel_mm_s2 = "
                            f"{rig.drives.max_accel_mm_s2:g} (smooth the corner or slow the "
                            "loop)")
