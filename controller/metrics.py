"""Tracking metrics of Duan et al. (2025), Tables 2-5.

VDPE (distal positioning error) of one trajectory point: the distance in the x-y plane of frame
B between the desired and the actual tip point, in mm (x, y are the two coordinates the
controller commands; z follows from the robot). Over a set of points:

* MVDPE: mean VDPE (mm); RMVDPE: MVDPE in percent of the robot length s.
* MaxVDPE: largest VDPE (mm); RMaxVDPE: MaxVDPE in percent of s.
* F... / L...: the same over the first / last loop of a run (FMVDPE, FRMVDPE, LMVDPE, ...).
* RMVDPE reduction: 100 (FRMVDPE - LRMVDPE) / FRMVDPE (percent).
* The paper's "mean value on three trajectories" row: the mean of each column over the
  trajectories, with the reduction recomputed from the mean F and L values (that is how its
  Tables 2 and 4 are consistent), see :func:`mean_row`.

Beside every x-y figure the 3-D error is reported (``*_3d_mm``): the distance to the desired
point lifted onto the robot's surface, z from the constant-curvature model unless given.

A tracker dropout leaves a non-finite actual point: such points are left out of every mean and
maximum and counted in ``n_missing``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.kinematics import THETA_R_MAX, z_exact

__all__ = [
    "LoopMetrics",
    "MetricsError",
    "TrajectoryMetrics",
    "loop_metrics",
    "mean_row",
    "trajectory_metrics",
    "vdpe_3d",
    "vdpe_xy",
]


class MetricsError(ValueError):
    """Inputs to a metric have the wrong shape, length or values."""


def _as_points(name: str, a: object, widths: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.ndim != 2 or arr.shape[1] not in widths:
        want = " or ".join(f"(N, {w})" for w in widths)
        raise MetricsError(f"{name} must have shape {want}, got {arr.shape}")
    return arr


def vdpe_xy(desired_xy: np.ndarray, actual: np.ndarray) -> np.ndarray:
    """(N,) x-y distance in mm between desired (N, 2) and actual (N, 2 or 3) points, frame B.

    A non-finite actual point gives NaN.
    """
    d = _as_points("desired_xy", desired_xy, (2,))
    a = _as_points("actual", actual, (2, 3))
    if d.shape[0] != a.shape[0]:
        raise MetricsError(f"desired has {d.shape[0]} points but actual has {a.shape[0]}")
    return np.hypot(a[:, 0] - d[:, 0], a[:, 1] - d[:, 1])


def vdpe_3d(desired_xyz: np.ndarray, actual_xyz: np.ndarray) -> np.ndarray:
    """(N,) 3-D distance in mm between desired and actual (N, 3) points, frame B."""
    d = _as_points("desired_xyz", desired_xyz, (3,))
    a = _as_points("actual", actual_xyz, (3,))
    if d.shape[0] != a.shape[0]:
        raise MetricsError(f"desired has {d.shape[0]} points but actual has {a.shape[0]}")
    return np.linalg.norm(a - d, axis=1)


@dataclass(frozen=True)
class LoopMetrics:
    """Errors over one loop (or over a whole run). mm, and percent of the robot length."""

    n_points: int  # points with a measurement
    n_missing: int  # points left out (non-finite actual)
    mvdpe_mm: float
    rmvdpe_pct: float
    max_vdpe_mm: float
    rmax_vdpe_pct: float
    mvdpe_3d_mm: float
    max_vdpe_3d_mm: float


def loop_metrics(e_xy: np.ndarray, e_3d: np.ndarray, length_mm: float) -> LoopMetrics:
    """Metrics of one set of point errors (mm); NaN entries are missing points."""
    ok = np.isfinite(e_xy) & np.isfinite(e_3d)
    n = int(ok.sum())
    if n == 0:
        nan = math.nan
        return LoopMetrics(0, int(e_xy.size), nan, nan, nan, nan, nan, nan)
    exy = e_xy[ok]
    e3 = e_3d[ok]
    mean = float(exy.mean())
    peak = float(exy.max())
    return LoopMetrics(
        n_points=n,
        n_missing=int(e_xy.size - n),
        mvdpe_mm=mean,
        rmvdpe_pct=100.0 * mean / length_mm,
        max_vdpe_mm=peak,
        rmax_vdpe_pct=100.0 * peak / length_mm,
        mvdpe_3d_mm=float(e3.mean()),
        max_vdpe_3d_mm=float(e3.max()),
    )


@dataclass(frozen=True)
class TrajectoryMetrics:
    """Metrics of a run of whole loops: over all points, per loop, first and last loop."""

    overall: LoopMetrics
    loops: tuple[LoopMetrics, ...]
    length_mm: float

    @property
    def first(self) -> LoopMetrics:
        """The first loop (F... columns of the paper)."""
        return self.loops[0]

    @property
    def last(self) -> LoopMetrics:
        """The last loop (L... columns of the paper)."""
        return self.loops[-1]

    @property
    def rmvdpe_reduction_pct(self) -> float:
        """100 (FRMVDPE - LRMVDPE) / FRMVDPE, percent."""
        return _reduction(self.first.rmvdpe_pct, self.last.rmvdpe_pct)

    def table_row(self) -> dict[str, float]:
        """The paper's column names -> values (mm or percent), for tables and JSON."""
        f, last, o = self.first, self.last, self.overall
        return {
            "FMVDPE": f.mvdpe_mm, "FRMVDPE": f.rmvdpe_pct,
            "FMaxVDPE": f.max_vdpe_mm, "FRMaxVDPE": f.rmax_vdpe_pct,
            "LMVDPE": last.mvdpe_mm, "LRMVDPE": last.rmvdpe_pct,
            "LMaxVDPE": last.max_vdpe_mm, "LRMaxVDPE": last.rmax_vdpe_pct,
            "RMVDPE Reduction": self.rmvdpe_reduction_pct,
            "MVDPE": o.mvdpe_mm, "RMVDPE": o.rmvdpe_pct,
            "MaxVDPE": o.max_vdpe_mm, "RMaxVDPE": o.rmax_vdpe_pct,
            "MVDPE 3D": o.mvdpe_3d_mm, "MaxVDPE 3D": o.max_vdpe_3d_mm,
        }


def _reduction(first: float, last: float) -> float:
    return 100.0 * (first - last) / first if first > 0 else math.nan


def mean_row(rows: list[dict[str, float]]) -> dict[str, float]:
    """The paper's "mean value on N trajectories" row of ``table_row`` dicts.

    Every column is the arithmetic mean; the RMVDPE reduction is recomputed from the mean
    FRMVDPE and LRMVDPE.
    """
    if not rows:
        raise MetricsError("mean_row needs at least one row")
    keys = rows[0].keys()
    for r in rows[1:]:
        if r.keys() != keys:
            raise MetricsError(f"rows have different columns: {sorted(keys)} vs {sorted(r)}")
    out = {k: float(np.mean([r[k] for r in rows])) for k in keys}
    if "FRMVDPE" in out and "LRMVDPE" in out:
        out["RMVDPE Reduction"] = _reduction(out["FRMVDPE"], out["LRMVDPE"])
    return out


def trajectory_metrics(desired: np.ndarray, actual: np.ndarray, points_per_loop: int,
                       length_mm: float, desired_z: np.ndarray | float | None = None
                       ) -> TrajectoryMetrics:
    """Overall, per-loop and first/last-loop metrics of a tracked run.

    ``desired`` (N, 2) x, y and ``actual`` (N, 3) tip points in mm, frame B, point k of the
    run against point k; N a whole number of loops of ``points_per_loop``. ``length_mm``: robot
    length s, the base of the relative figures. ``desired_z`` (scalar or (N,), mm) lifts the
    desired points for the 3-D error; None takes z of the constant-curvature model, eq. (5).
    """
    d = _as_points("desired", desired, (2,))
    a = _as_points("actual", actual, (3,))
    n = d.shape[0]
    if a.shape[0] != n:
        raise MetricsError(f"desired has {n} points but actual has {a.shape[0]}")
    if isinstance(points_per_loop, bool) or not isinstance(points_per_loop, (int, np.integer)) \
            or points_per_loop < 1:
        raise MetricsError(f"points_per_loop = {points_per_loop!r}: expected a whole number >= 1")
    if n == 0 or n % points_per_loop:
        raise MetricsError(f"{n} points are not a whole number (>= 1) of loops of "
                           f"points_per_loop = {points_per_loop}")
    if not (isinstance(length_mm, (int, float)) and math.isfinite(length_mm) and length_mm > 0):
        raise MetricsError(f"length_mm = {length_mm!r}: must be a positive number")
    if not np.all(np.isfinite(d)):
        raise MetricsError("desired points must be finite")
    if desired_z is None:
        reach = length_mm * (1.0 - math.cos(THETA_R_MAX)) / THETA_R_MAX
        if np.any(np.hypot(d[:, 0], d[:, 1]) > reach):
            raise MetricsError(f"a desired point lies beyond the constant-curvature reach "
                               f"{reach:.1f} mm from the axis: give desired_z")
        z = z_exact(d[:, 0], d[:, 1], float(length_mm))
    else:
        z = np.broadcast_to(np.asarray(desired_z, dtype=float), (n,))
        if not np.all(np.isfinite(z)):
            raise MetricsError("desired_z must be finite")
    e_xy = vdpe_xy(d, a)
    e_3d = vdpe_3d(np.column_stack([d, z]), a)
    loops = tuple(loop_metrics(e_xy[i:i + points_per_loop], e_3d[i:i + points_per_loop],
                               float(length_mm))
                  for i in range(0, n, points_per_loop))
    return TrajectoryMetrics(loop_metrics(e_xy, e_3d, float(length_mm)), loops, float(length_mm))
