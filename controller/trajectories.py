"""Desired tip trajectories of Duan et al. (2025), sec. 3.

A trajectory is one closed loop of desired tip points (x, y) in mm in frame B (z follows from the
robot), repeated loop after loop. The paper's experiments track a circle, a rectangle and a
triangle with 100 points per loop (the data cache pool holds one loop); its training data come
from six circles of 36 ... 216 mm diameter. The figure-eight is ours (a harder transfer test).

Every loop holds exactly ``n_points`` points, spaced uniformly by arc length along the closed
path (constant tip speed), the first point at a fixed start: the circle starts on the +x axis,
the figure-eight at its crossing, the polygons at their first corner. The last point is not
repeated: point ``n_points`` is point 0 of the next loop. A polygon has every corner among its
points (the corners are where the tracking error peaks, so they must be commanded): each side
gets a whole number of equal steps, shared out in proportion to the side lengths, so spacing
is uniform on each side and differs between sides by a few percent (at 100 points: rectangle
4.83 / 4.76 mm, triangle 4.24 / 4.12 mm).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "DEFAULT_LOOPS",
    "DEFAULT_LOOP_PERIOD_S",
    "TRAJECTORY_NAMES",
    "Trajectory",
    "TrajectoryError",
    "circle",
    "data_collection_circles",
    "figure_eight",
    "make_trajectory",
    "rectangle",
    "resample_closed",
    "summary_trajectory",
    "triangle",
    "workspace_ok",
]

DEFAULT_LOOPS = 10  # loops of a closed path when a run names no count
DEFAULT_LOOP_PERIOD_S = 20.0  # 100 points at 5 Hz; a 120 mm circle at ~19 mm/s tip speed
DATA_COLLECTION_DIAMETERS_MM = (36.0, 72.0, 108.0, 144.0, 180.0, 216.0)


class TrajectoryError(ValueError):
    """A trajectory name, size or point count is invalid."""


@dataclass(frozen=True, eq=False)
class Trajectory:
    """One closed loop of desired tip points, repeated; or, with ``closed=False``, an open
    path run once.

    ``points``: (N, 2) x, y in mm in frame B (read-only). ``loop_period_s``: time for one loop;
    point k (counted over all loops) is due at ``k * sample_period_s``. An open path's last
    point is due at ``(N - 1) * sample_period_s``, and the desired point stays there after it.
    """

    name: str
    points: np.ndarray
    loop_period_s: float = DEFAULT_LOOP_PERIOD_S
    closed: bool = True
    _closed: np.ndarray = field(init=False, repr=False)
    _xs: tuple[float, ...] = field(init=False, repr=False)  # the closed path as Python floats:
    _ys: tuple[float, ...] = field(init=False, repr=False)  # per tick, cheaper than numpy rows

    def __post_init__(self) -> None:
        pts = np.array(self.points, dtype=float)  # own copy, never a view of the caller's array
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 3:
            raise TrajectoryError(
                f"trajectory {self.name!r}: points must have shape (N >= 3, 2), got {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise TrajectoryError(f"trajectory {self.name!r}: points must be finite")
        _check_size("loop_period_s", self.loop_period_s)
        pts.setflags(write=False)
        # an open path's end is held: its "closing" point is its last point again
        closed = np.vstack([pts, pts[:1] if self.closed else pts[-1:]])
        closed.setflags(write=False)
        object.__setattr__(self, "closed", bool(self.closed))
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "loop_period_s", float(self.loop_period_s))
        object.__setattr__(self, "_closed", closed)
        object.__setattr__(self, "_xs", tuple(float(v) for v in closed[:, 0]))
        object.__setattr__(self, "_ys", tuple(float(v) for v in closed[:, 1]))

    @property
    def n_points(self) -> int:
        """Points per loop."""
        return int(self.points.shape[0])

    @property
    def sample_period_s(self) -> float:
        """Time between two consecutive points (s)."""
        return self.loop_period_s / self.n_points

    @property
    def duration_s(self) -> float:
        """An open path: time from its first point to its last (s); a closed one: one loop."""
        if self.closed:
            return self.loop_period_s
        return (self.n_points - 1) * self.sample_period_s

    @property
    def perimeter_mm(self) -> float:
        """Length of the closed polyline through the points (an open path: of the path), mm."""
        return float(np.sum(np.linalg.norm(np.diff(self._closed, axis=0), axis=1)))

    def loop(self, n: int = 0) -> np.ndarray:
        """The (N, 2) points of loop ``n`` (n >= 0; every loop is the same, read-only)."""
        if n < 0:
            raise TrajectoryError(f"loop index must be >= 0, got {n}")
        return self.points

    def point(self, k: int) -> np.ndarray:
        """Point ``k`` counted over all loops (k >= 0): ``points[k % N]``, (2,) mm (an open
        path: ``k < N``)."""
        if k < 0 or (not self.closed and k >= self.n_points):
            limit = "" if self.closed else f" and < {self.n_points} (an open path)"
            raise TrajectoryError(f"point index must be >= 0{limit}, got {k}")
        return self.points[k % self.n_points]

    def index_at(self, t_s: float) -> int:
        """Index (over all loops) of the last point due at or before time ``t_s`` >= 0."""
        if t_s < 0:
            raise TrajectoryError(f"time must be >= 0, got {t_s}")
        return math.floor(t_s / self.sample_period_s + 1e-9)

    def position_at(self, t_s: float, out: np.ndarray | None = None) -> np.ndarray:
        """Desired (x, y) in mm at time ``t_s``, linear between points (no allocation with out)."""
        if t_s < 0:
            raise TrajectoryError(f"time must be >= 0, got {t_s}")
        u = t_s / self.sample_period_s
        u = u % self.n_points if self.closed else min(u, self.n_points - 1.0)
        k = int(u)
        if k >= self.n_points:  # float rounding at the very end of a loop
            k = self.n_points - 1
        f = u - k
        if out is None:
            out = np.empty(2)
        xs, ys = self._xs, self._ys
        x0, y0 = xs[k], ys[k]
        out[0] = x0 + f * (xs[k + 1] - x0)
        out[1] = y0 + f * (ys[k + 1] - y0)
        return out

    def max_radius_mm(self) -> float:
        """Largest distance of a point from the robot axis (mm)."""
        return float(np.max(np.hypot(self.points[:, 0], self.points[:, 1])))


# ------------------------------------------------------------------------------------ shapes


def _check_size(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TrajectoryError(f"{name} = {value!r}: expected a number") from None
    if not math.isfinite(v) or v <= 0.0:
        raise TrajectoryError(f"{name} = {value!r}: must be positive and finite")
    return v


def _check_n(n_points: int) -> int:
    if isinstance(n_points, bool) or not isinstance(n_points, (int, np.integer)):
        raise TrajectoryError(f"n_points = {n_points!r}: expected a whole number >= 3")
    if n_points < 3:
        raise TrajectoryError(f"n_points = {n_points}: must be >= 3")
    return int(n_points)


def resample_closed(vertices: np.ndarray, n_points: int) -> np.ndarray:
    """N points uniform by arc length along the closed polyline through ``vertices``."""
    closed = np.vstack([vertices, vertices[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.arange(n_points) * (cum[-1] / n_points)
    return np.column_stack([np.interp(s, cum, closed[:, 0]), np.interp(s, cum, closed[:, 1])])


def _sample_polygon(corners: np.ndarray, n_points: int) -> np.ndarray:
    """N points on the closed polygon, every corner included, equal steps along each side.

    Steps per side: largest-remainder share of ``n_points`` by side length, at least one.
    """
    n_sides = corners.shape[0]
    if n_points < n_sides:
        raise TrajectoryError(
            f"n_points = {n_points}: a polygon with {n_sides} corners needs at least {n_sides}")
    ends = np.roll(corners, -1, axis=0)
    length = np.linalg.norm(ends - corners, axis=1)
    share = n_points * length / length.sum()
    steps = np.maximum(np.floor(share).astype(int), 1)
    while steps.sum() < n_points:  # hand the rest to the sides that lost most in rounding
        steps[np.argmax(share - steps)] += 1
    while steps.sum() > n_points:  # only after the max(.., 1) above
        steps[np.argmax(np.where(steps > 1, steps - share, -np.inf))] -= 1
    pieces = [a + np.arange(k)[:, None] / k * (b - a)
              for a, b, k in zip(corners, ends, steps, strict=True)]
    return np.vstack(pieces)


def circle(diameter_mm: float = 120.0, n_points: int = 100,
           loop_period_s: float = DEFAULT_LOOP_PERIOD_S) -> Trajectory:
    """Circle about the axis, counter-clockwise from (+d/2, 0)."""
    d = _check_size("diameter_mm", diameter_mm)
    n = _check_n(n_points)
    a = 2.0 * np.pi * np.arange(n) / n
    pts = 0.5 * d * np.column_stack([np.cos(a), np.sin(a)])
    return Trajectory("circle", pts, loop_period_s)


def rectangle(width_mm: float = 140.0, height_mm: float = 100.0, n_points: int = 100,
              loop_period_s: float = DEFAULT_LOOP_PERIOD_S) -> Trajectory:
    """Axis-centred rectangle, width along x; counter-clockwise from corner (+w/2, -h/2)."""
    w = _check_size("width_mm", width_mm) / 2.0
    h = _check_size("height_mm", height_mm) / 2.0
    n = _check_n(n_points)
    corners = np.array([[w, -h], [w, h], [-w, h], [-w, -h]])
    return Trajectory("rectangle", _sample_polygon(corners, n), loop_period_s)


def triangle(side_mm: float = 140.0, n_points: int = 100,
             loop_period_s: float = DEFAULT_LOOP_PERIOD_S) -> Trajectory:
    """Equilateral triangle, centroid on the axis, apex on +y; counter-clockwise from the apex."""
    a = _check_size("side_mm", side_mm)
    n = _check_n(n_points)
    rc = a / math.sqrt(3.0)  # circumradius
    ang = np.deg2rad([90.0, 210.0, 330.0])
    corners = rc * np.column_stack([np.cos(ang), np.sin(ang)])
    return Trajectory("triangle", _sample_polygon(corners, n), loop_period_s)


def figure_eight(width_mm: float = 120.0, height_mm: float = 60.0, n_points: int = 100,
                 loop_period_s: float = DEFAULT_LOOP_PERIOD_S) -> Trajectory:
    """Lemniscate of Gerono x = w/2 sin t, y = h/2 sin 2t, crossing at the axis.

    Starts at the crossing (0, 0) heading to +x +y; uniform by arc length.
    """
    w = _check_size("width_mm", width_mm) / 2.0
    h = _check_size("height_mm", height_mm) / 2.0
    n = _check_n(n_points)
    t = np.linspace(0.0, 2.0 * np.pi, 4096 * 4, endpoint=False)
    dense = np.column_stack([w * np.sin(t), h * np.sin(2.0 * t)])
    return Trajectory("figure-eight", resample_closed(dense, n), loop_period_s)


_FACTORIES: dict[str, Callable[..., Trajectory]] = {
    "circle": circle,
    "rectangle": rectangle,
    "triangle": triangle,
    "figure-eight": figure_eight,
}
_SIZE_KEYS = {
    "circle": ("diameter_mm",),
    "rectangle": ("width_mm", "height_mm"),
    "triangle": ("side_mm",),
    "figure-eight": ("width_mm", "height_mm"),
}
TRAJECTORY_NAMES: tuple[str, ...] = tuple(_FACTORIES)


def make_trajectory(name: str, n_points: int = 100, **size: float) -> Trajectory:
    """Trajectory by name with its default size, or sizes in mm given as keywords.

    Names and keywords: circle (diameter_mm), rectangle (width_mm, height_mm), triangle
    (side_mm), figure-eight (width_mm, height_mm); all also take loop_period_s.
    """
    if not isinstance(name, str):
        raise TrajectoryError(
            f"trajectory name must be a string, got {name!r}; valid: {', '.join(TRAJECTORY_NAMES)}")
    key = name.strip().lower().replace("_", "-")
    if key == "figure8":
        key = "figure-eight"
    if key not in _FACTORIES:
        raise TrajectoryError(
            f"unknown trajectory {name!r}; valid names: {', '.join(TRAJECTORY_NAMES)}")
    allowed = (*_SIZE_KEYS[key], "loop_period_s")
    unknown = sorted(set(size) - set(allowed))
    if unknown:
        raise TrajectoryError(
            f"trajectory {key!r} has no parameter {unknown[0]!r}; allowed: {', '.join(allowed)}")
    return _FACTORIES[key](n_points=n_points, **size)


def summary_trajectory(summary: Mapping[str, Any]) -> Trajectory:
    """The trajectory a run's ``summary.json`` names: its name, points per loop, sizes
    (``trajectory_size``, mm; absent in runs before it was recorded: the default size) and
    loop period; a path from a file is in it point by point (``trajectory_points``)."""
    if summary.get("trajectory_points"):
        return Trajectory(summary["trajectory"], np.asarray(summary["trajectory_points"]),
                          float(summary["loop_period_s"]),
                          closed=bool(summary.get("trajectory_closed", True)))
    return make_trajectory(summary["trajectory"], int(summary["points_per_loop"]),
                           loop_period_s=float(summary["loop_period_s"]),
                           **dict(summary.get("trajectory_size") or {}))


def data_collection_circles(n_points: int = 100,
                            loop_period_s: float = DEFAULT_LOOP_PERIOD_S) -> list[Trajectory]:
    """The paper's six data-collection circles, 36, 72, ..., 216 mm in diameter."""
    return [circle(d, n_points, loop_period_s) for d in DATA_COLLECTION_DIAMETERS_MM]


def workspace_ok(points: np.ndarray, max_radius_mm: float) -> bool:
    """True when every (x, y[, z]) point lies within ``max_radius_mm`` of the robot axis."""
    r_max = _check_size("max_radius_mm", max_radius_mm)
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise TrajectoryError(f"points must have shape (N, 2) or (N, 3), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        return False
    return bool(np.all(np.hypot(pts[:, 0], pts[:, 1]) <= r_max))


SIX_CIRCLE_SAMPLES = 4025  # the paper's count (sec. 2.2.2)


def six_circle_counts(total: int = SIX_CIRCLE_SAMPLES,
                      diameters: Sequence[float] = (36.0, 72.0, 108.0, 144.0, 180.0, 216.0)
                      ) -> list[int]:
    """Samples per circle, proportional to its perimeter (constant tip speed), summing to total."""
    d = np.asarray(diameters, float)
    raw = total * d / d.sum()
    counts = np.floor(raw).astype(int)
    counts[np.argsort(raw - counts)[::-1][: total - counts.sum()]] += 1
    return [int(c) for c in counts]
