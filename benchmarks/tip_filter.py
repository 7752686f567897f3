"""The tip filter offline: corners, straight-line noise and outliers, current against adaptive.

Ground truth: each trajectory of ``controller.trajectories`` (circle, rectangle, triangle, one
loop in ``--loop-period-s``, 10 s) as ``Trajectory.position_at`` gives the setpoint, passed
through a critically damped second-order low-pass 1 / (tau s + 1)^2 (``--lag-s`` = tau, by
default both 0.01 s, corners as sharp as the closed loop's run logs show them, and 0.04 s,
rounded ones), integrated on a 1 ms grid; z is held at ``Z_MM``. The tip is in frame B (mm).

Tracker: frames at ``frame_rate_hz`` (60 Hz) on the tracker's own clock (a phase offset
against the loop), each the truth at the frame's sample time plus Gaussian noise
``--noise-mm`` per axis; ``--outlier-rate`` of the frames are displaced by 5-20 mm in a random
direction (single-frame outliers); one dropout of ``--dropout-s`` (tool missing) per run, in
the second scored loop. A frame is available ``--latency-s`` after it was sampled.

Loop: ``rate_hz`` (250 Hz) ticks; per tick the newest available frame not yet fused is fused
(received at the tick's time) and the filter predicts to the tick, as ``ControlLoop`` does.
The first loop warms up; the next ``--loops`` are scored. Figures per trajectory and filter:

* ``point_mean_mm`` / ``point_max_mm``: x-y distance between the filtered tip and the truth at
  the trajectory's point times (100 per loop: what the quality monitor samples), frames the
  filter calls lost left out (as the monitor does);
* ``corner_mean_mm`` / ``corner_max_mm``: the same at the two points after each corner;
* ``dropout_max_mm``: the largest point error in the dropout and ``SETTLE_S`` after it (left
  out of the point figures above), ``lost_points``: points the filter called lost;
* ``rms_mm``: RMS x-y error over all ticks not lost; ``rms_smooth_mm``: over ticks at least
  ``SETTLE_S`` after a corner, an outlier or the dropout (the straight-line noise);
* the filter's counts (gated, reinitialised, manoeuvres, jumps), the outliers injected and how
  many of them the filter took (``outliers_taken``: should be 0);
* ``tick_us``: the filter's work per 250 Hz tick (wall time, median; machine-dependent).

Filters: ``current`` (the constant-velocity filter as it was: no manoeuvre adaptation, a
restart with zero velocity after ``REINIT_AFTER_REJECTS`` gated frames), ``q2000`` (the same
with ``process_accel_mm_s2`` = 2000), ``adaptive`` (``TipFilter``'s defaults) and ``newest``
(no filter: the newest raw frame, for reference).

    python -m benchmarks.tip_filter --json PATH [--loops 3] [--seeds 3] [--latency-s 0.04]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from benchmarks.report import write_json
from controller.loop.tip_filter import FuseResult, TipFilter
from controller.rig_config import RigConfig, load_rig
from controller.trajectories import Trajectory, make_trajectory

__all__ = ["FILTERS", "TRAJECTORIES", "Scenario", "corner_indices", "evaluate", "main",
           "make_frames", "tick_cost_us", "true_path"]

TRAJECTORIES = ("circle", "rectangle", "triangle")
Z_MM = 190.0  # tip height held constant (the filter's axes are independent)
GRID_S = 1e-3  # truth integration step
SETTLE_S = 0.3  # after a corner, an outlier or the dropout: not "straight line"
OUTLIER_MM = (5.0, 20.0)  # displacement range of a single-frame outlier
FRAME_PHASE_S = 0.0037  # tracker clock against the loop's
DEFAULT_LAGS_S = (0.01, 0.04)  # sharp corners (as in the closed loop's run logs) and rounded


@dataclasses.dataclass(frozen=True)
class Scenario:
    """Settings of one evaluation (units: s, mm, Hz)."""

    loop_period_s: float = 10.0
    loops: int = 3  # scored loops (one more warms up first)
    lag_s: float = 0.04
    noise_mm: float = 0.25
    latency_s: float = 0.040
    outlier_rate: float = 0.01
    dropout_s: float = 0.5
    seed: int = 0


def _make_current(rig: RigConfig, process_accel_mm_s2: float | None = None) -> TipFilter:
    """The constant-velocity filter as it was (no manoeuvre adaptation), optionally with
    another process noise."""
    loop = rig.loop if process_accel_mm_s2 is None else dataclasses.replace(
        rig.loop, process_accel_mm_s2=process_accel_mm_s2)
    return TipFilter(loop, rig.tracker, rig.safety, manoeuvre_sigma=math.inf,
                     manoeuvre_accel_mm_s2=0.0, max_tip_speed_mm_s=0.0)


FILTERS: dict[str, Callable[[RigConfig], TipFilter] | None] = {
    "current": _make_current,
    "q2000": lambda rig: _make_current(rig, process_accel_mm_s2=2000.0),
    "adaptive": TipFilter.from_rig,
    "newest": None,
}


def true_path(traj: Trajectory, t_end_s: float, lag_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Truth on the 1 ms grid: times (n,) s from 0 and tip (n, 3) mm in B, the setpoint through
    1 / (lag_s s + 1)^2, starting at rest on the first point."""
    n = math.ceil(t_end_s / GRID_S) + 1
    t = np.arange(n) * GRID_S
    out = np.empty((n, 3))
    out[:, 2] = Z_MM
    alpha = 1.0 - math.exp(-GRID_S / lag_s) if lag_s > 0 else 1.0
    xy = np.empty(2)
    traj.position_at(0.0, out=xy)
    y1x, y1y = float(xy[0]), float(xy[1])
    y2x, y2y = y1x, y1y
    for i in range(n):
        traj.position_at(float(t[i]), out=xy)
        y1x += alpha * (float(xy[0]) - y1x)
        y1y += alpha * (float(xy[1]) - y1y)
        y2x += alpha * (y1x - y2x)
        y2y += alpha * (y1y - y2y)
        out[i, 0], out[i, 1] = y2x, y2y
    return t, out


def _truth_at(t_grid: np.ndarray, path: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, t_grid, path[:, i]) for i in range(3)], axis=1)


@dataclasses.dataclass
class Frames:
    """Tracker frames of one run: sample times (s), positions (n, 3) mm (NaN rows: missing),
    which are outliers."""

    t_s: np.ndarray
    pos_mm: np.ndarray
    outlier: np.ndarray
    dropout: tuple[float, float]


def make_frames(t_grid: np.ndarray, path: np.ndarray, sc: Scenario, rate_hz: float,
                rng: np.random.Generator) -> Frames:
    """60 Hz frames of the truth with noise, single-frame outliers and one dropout."""
    t_end = float(t_grid[-1])
    t = np.arange(FRAME_PHASE_S, t_end, 1.0 / rate_hz)
    pos = _truth_at(t_grid, path, t) + rng.normal(0.0, sc.noise_mm, (t.size, 3))
    outlier = rng.random(t.size) < sc.outlier_rate
    n_out = int(outlier.sum())
    d = rng.normal(size=(n_out, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pos[outlier] += d * rng.uniform(*OUTLIER_MM, n_out)[:, None]
    # the dropout: somewhere in the second scored loop
    t0 = sc.loop_period_s * (2.0 + rng.uniform(0.1, 0.8))
    drop = (t >= t0) & (t < t0 + sc.dropout_s)
    pos[drop] = math.nan
    outlier &= ~drop
    return Frames(t, pos, outlier, (t0, t0 + sc.dropout_s))


def corner_indices(traj: Trajectory, min_turn_rad: float = 0.5) -> np.ndarray:
    """Indices of the points where the path turns by more than ``min_turn_rad``."""
    p = traj.points
    d_in = p - np.roll(p, 1, axis=0)
    d_out = np.roll(p, -1, axis=0) - p
    cross = d_in[:, 0] * d_out[:, 1] - d_in[:, 1] * d_out[:, 0]
    dot = (d_in * d_out).sum(axis=1)
    return np.flatnonzero(np.abs(np.arctan2(cross, dot)) > min_turn_rad)


def _run_one(make: Callable[[RigConfig], TipFilter] | None, rig: RigConfig, traj: Trajectory,
             sc: Scenario, t_grid: np.ndarray, path: np.ndarray, fr: Frames) -> dict:
    rate = rig.loop.rate_hz
    dt = 1.0 / rate
    n_ticks = round((sc.loops + 1) * sc.loop_period_s * rate)
    ticks_per_point = round(traj.sample_period_s * rate)
    t_ticks = np.arange(n_ticks) * dt
    truth = _truth_at(t_grid, path, t_ticks)
    avail = fr.t_s + sc.latency_s
    filt = None if make is None else make(rig)
    est = np.full((n_ticks, 2), math.nan)
    lost = np.zeros(n_ticks, dtype=bool)
    taken = 0
    j = 0  # next frame to fuse
    newest = np.full(3, math.nan)
    p = np.empty(3)
    nf = fr.t_s.size
    for i in range(n_ticks):
        now = float(t_ticks[i])
        k = j
        while k < nf and avail[k] <= now:
            k += 1
        if k > j:  # the newest available frame (the client gets one reply per request)
            j = k
            row = fr.pos_mm[k - 1]
            frame = 1000 + k - 1
            if filt is None:
                if math.isfinite(row[0]):
                    newest[:] = row
            elif math.isfinite(row[0]):
                p[:] = row
                res = filt.fuse(frame, p, now)
                if fr.outlier[k - 1] and res in (FuseResult.ACCEPTED, FuseResult.INITIALISED):
                    taken += 1
            else:
                filt.fuse(frame, None, now)
        if filt is None:
            est[i] = newest[:2]
            lost[i] = not math.isfinite(newest[0])
        else:
            filt.predict(now)
            est[i] = filt.position[:2]
            lost[i] = filt.lost
    err = np.hypot(est[:, 0] - truth[:, 0], est[:, 1] - truth[:, 1])
    scored = t_ticks >= sc.loop_period_s
    ok = scored & ~lost & np.isfinite(err)
    in_drop = (t_ticks >= fr.dropout[0]) & (t_ticks < fr.dropout[1] + sc.latency_s + SETTLE_S)
    # ticks near a corner, an outlier or the dropout
    busy = np.zeros(n_ticks, dtype=bool)
    corners = corner_indices(traj)
    events = [c * traj.sample_period_s + loop * sc.loop_period_s
              for loop in range(sc.loops + 1) for c in corners]
    events += list(fr.t_s[fr.outlier] + sc.latency_s)
    for te in events:
        busy |= (t_ticks >= te) & (t_ticks < te + SETTLE_S)
    busy |= in_drop
    points = np.arange(0, n_ticks, ticks_per_point)
    dpts = points[ok[points] & in_drop[points]]
    pts = points[ok[points] & ~in_drop[points]]
    n = traj.n_points
    after = np.zeros(n, dtype=bool)
    for c in corners:
        after[(c + 1) % n] = after[(c + 2) % n] = True
    cpts = pts[after[(pts // ticks_per_point) % n]]
    smooth = ok & ~busy
    out = {
        "point_mean_mm": float(err[pts].mean()),
        "point_max_mm": float(err[pts].max()),
        "corner_mean_mm": float(err[cpts].mean()) if cpts.size else math.nan,
        "corner_max_mm": float(err[cpts].max()) if cpts.size else math.nan,
        "rms_mm": float(np.sqrt((err[ok] ** 2).mean())),
        "rms_smooth_mm": float(np.sqrt((err[smooth] ** 2).mean())),
        "dropout_max_mm": float(err[dpts].max()) if dpts.size else math.nan,
        "lost_points": int((scored[points] & lost[points]).sum()),
        "outliers": int(fr.outlier.sum()),
    }
    if filt is not None:
        out.update(gated=filt.gated, reinitialised=filt.reinitialised,
                   manoeuvres=filt.manoeuvres, jumps=filt.jumps, outliers_taken=taken)
    return out


def evaluate(rig: RigConfig, sc: Scenario, trajectories: Sequence[str] = TRAJECTORIES,
             filters: Sequence[str] = tuple(FILTERS), seeds: int = 1) -> dict:
    """Figures per trajectory and filter (means over ``seeds``; maxima and counts: the worst /
    the sum). The rig's tracker latency is replaced by the scenario's (the filter is told the
    latency it sees)."""
    rig = rig.replace(tracker=dataclasses.replace(rig.tracker, latency_s=sc.latency_s),
                      loop=dataclasses.replace(rig.loop, measurement_noise_mm=sc.noise_mm))
    res: dict = {}
    for name in trajectories:
        base = make_trajectory(name)
        traj = Trajectory(name, base.points, sc.loop_period_s)
        t_grid, path = true_path(traj, (sc.loops + 1) * sc.loop_period_s + 1.0, sc.lag_s)
        runs: dict[str, list[dict]] = {f: [] for f in filters}
        for seed in range(sc.seed, sc.seed + seeds):
            rng = np.random.default_rng(seed)
            fr = make_frames(t_grid, path, sc, rig.tracker.frame_rate_hz, rng)
            for f in filters:
                runs[f].append(_run_one(FILTERS[f], rig, traj, sc, t_grid, path, fr))
        res[name] = {f: _combine(r) for f, r in runs.items()}
    return res


def _combine(runs: list[dict]) -> dict:
    out = {}
    for key in runs[0]:
        vals = [r[key] for r in runs]
        if key.endswith("_max_mm"):
            out[key] = max(vals)
        elif isinstance(vals[0], int):
            out[key] = int(sum(vals))
        else:
            out[key] = float(np.mean(vals))
    return out


def tick_cost_us(rig: RigConfig, make: Callable[[RigConfig], TipFilter], n: int = 20000,
                 repeats: int = 5) -> float:
    """Median wall time (us) of one loop tick's filter work (a fuse every fourth tick, a
    predict every tick) on the rectangle's frames with noise: the cost the loop pays."""
    traj = Trajectory("rectangle", make_trajectory("rectangle").points, 10.0)
    t_grid, path = true_path(traj, n * 0.004 / 4 + 1.0, 0.01)
    rng = np.random.default_rng(0)
    frames = [(1000 + k, row) for k, row in enumerate(
        _truth_at(t_grid, path, np.arange(n // 4) / 60.0) + rng.normal(0.0, 0.25, (n // 4, 3)))]
    best = []
    for _ in range(repeats):
        f = make(rig)
        t0 = time.perf_counter()
        for i in range(n):
            now = i * 0.004
            if i % 4 == 0:
                k, row = frames[i // 4]
                f.fuse(k, row, k / 60.0 + 0.017)
            f.predict(now)
        best.append((time.perf_counter() - t0) / n * 1e6)
    return float(np.median(best))


def _finite(obj: object) -> object:
    """NaN (no corners on the circle) as null: strict JSON."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _table(res: dict, filters: Sequence[str]) -> str:
    cols = ["point_mean_mm", "point_max_mm", "corner_mean_mm", "corner_max_mm", "rms_mm",
            "rms_smooth_mm", "dropout_max_mm", "gated", "reinitialised", "manoeuvres", "jumps",
            "outliers", "outliers_taken", "lost_points"]
    heads = ["pt mean", "pt max", "corner mean", "corner max", "rms", "rms smooth",
             "dropout max", "gated", "reinit", "manoeuvre", "jumps", "outliers", "taken",
             "lost pts"]
    lines = ["| trajectory | filter | " + " | ".join(heads) + " |",
             "|---|---|" + "---|" * len(heads)]
    for traj, by_f in res.items():
        for f in filters:
            r = by_f[f]
            cells = []
            for c in cols:
                v = r.get(c, "")
                cells.append(f"{v:.3f}" if isinstance(v, float) else str(v))
            lines.append(f"| {traj} | {f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.tip_filter", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, required=True, help="write the figures here")
    d = Scenario()
    ap.add_argument("--loops", type=int, default=d.loops, help="scored loops per run")
    ap.add_argument("--seeds", type=int, default=3, help="runs per trajectory (seeds 0..n-1)")
    ap.add_argument("--loop-period-s", type=float, default=d.loop_period_s)
    ap.add_argument("--lag-s", type=float, action="append",
                    help=f"tip low-pass time constant (repeatable; default: {DEFAULT_LAGS_S})")
    ap.add_argument("--noise-mm", type=float, default=d.noise_mm)
    ap.add_argument("--latency-s", type=float, default=d.latency_s)
    ap.add_argument("--outlier-rate", type=float, default=d.outlier_rate)
    ap.add_argument("--dropout-s", type=float, default=d.dropout_s)
    ap.add_argument("--trajectory", choices=TRAJECTORIES, action="append",
                    help="only these (repeatable; default: all three)")
    args = ap.parse_args(argv)
    for name in ("loops", "seeds"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1")
    for name in ("loop_period_s", "noise_mm"):
        if not getattr(args, name) > 0:
            ap.error(f"--{name.replace('_', '-')} must be > 0")
    lags = tuple(args.lag_s) if args.lag_s else DEFAULT_LAGS_S
    for name in ("latency_s", "dropout_s"):
        if not getattr(args, name) >= 0:
            ap.error(f"--{name.replace('_', '-')} must be >= 0")
    if not all(lag >= 0 for lag in lags):
        ap.error("--lag-s must be >= 0")
    if not 0.0 <= args.outlier_rate < 1.0:
        ap.error("--outlier-rate must be in [0, 1)")
    rig = load_rig()
    t0 = time.perf_counter()
    trajs = tuple(args.trajectory) if args.trajectory else TRAJECTORIES
    by_lag = {}
    for lag in lags:
        sc = Scenario(args.loop_period_s, args.loops, lag, args.noise_mm, args.latency_s,
                      args.outlier_rate, args.dropout_s)
        res = evaluate(rig, sc, trajs, seeds=args.seeds)
        by_lag[f"{lag:g}"] = {"scenario": dataclasses.asdict(sc), "trajectories": res}
        print(f"\nlag {lag:g} s ({args.seeds} seed(s) x {sc.loops} scored loops of "
              f"{sc.loop_period_s:g} s; noise {sc.noise_mm:g} mm, latency {sc.latency_s:g} s, "
              f"outliers {sc.outlier_rate:.1%}, dropout {sc.dropout_s:g} s)")
        print(_table(res, tuple(FILTERS)))
    cost = {name: tick_cost_us(rig, FILTERS[name]) for name in ("current", "adaptive")}
    print("\nfilter work per tick (us, median): " + ", ".join(
        f"{k} {v:.2f}" for k, v in cost.items()))
    wall = time.perf_counter() - t0
    print(f"\nreference: the filter's old corner error in the closed loop, 6.2-6.8 mm (run log); "
          f"issue 7's closed-loop goal 0.5 mm MVDPE; {wall:.1f} s")
    doc = {"lags_s": by_lag, "seeds": args.seeds, "tick_us": cost, "wall_s": wall}
    write_json(args.json, _finite(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
