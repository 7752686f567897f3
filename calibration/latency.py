"""The tracker's latency, measured from the registration sweep (``tracker.latency_s``).

The tip filter dates tracker frame k at t_k = n_k / rate + m - L on the host's clock (frame
number n_k, the tracker's frame rate, m the smallest arrival offset a_k - n_k / rate seen: an
arrival is never early; ``controller.loop.tip_filter``), L being the latency from the camera's
exposure to the reply the host reads. A datasheet gives L to a few ms; a wrong L dates every
frame early or late, and the estimate trails or leads a moving tip by speed x error (13 ms on a
42 mm/s circle: 0.55 mm, which the loop then drives onto the path, moving the tip off it).

While the registration sweep turns the bend around the axis, the encoders give the pattern's
direction phi_enc(t) = atan2(q2 - q4, q1 - q3) (relative to the zero) on every tick, and each
frame gives the tip's azimuth about the registered axis. At every hold the tip's azimuth sits
at phi + d(phi, sweep): friction's lag and the robot's own asymmetry, measured there. Moving,
the tip is where the same offsets put it (quasi-static), at the frame's exposure time. So for
the right L

    az_k - d(phi_enc(t_k), sweep) = phi_enc(t_k),  t_k = n_k / rate + m - L,

and L is the one number that makes the sweep's frames agree with its encoders: a 1-D robust
least squares, searched over ``SEARCH_S``. Whatever delays the tip behind its encoders (the
backbone's own dynamics) counts in L too, as the filter needs it to.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from calibration.registration import PoseObservation, Registration, mean_pose

__all__ = ["LatencyError", "LatencyEstimate", "SweepMotion", "estimate_latency",
           "measured_latency_s", "with_measured_latency"]

SEARCH_S = (0.0, 0.15)  # latencies searched (s)
GRID_S = 0.0005  # the search's first grid
SKIP_S = 0.25  # the start of each moving segment: friction and the drives' acceleration
MIN_FRAMES = 40  # moving frames needed
MIN_RATE_SHARE = 0.5  # frames where the pattern turns slower than this share of the median


class LatencyError(RuntimeError):
    """The sweep cannot give the latency (too few moving frames, no holds, no motion)."""


@dataclass(frozen=True)
class SweepMotion:
    """One moving segment of the sweep: the encoders on every tick and the frames that arrived.

    ``times_s`` (n,) and ``modules_mm`` (n, 4): each tick's time on the host clock (s;
    ``RigIO.clock_s``) and the encoder module positions; ``frame_times_s`` (m,) the host time of
    each frame's arrival (that of the tick it was read at), ``frame_numbers`` (m,),
    ``positions_mm`` (m, 3) and
    ``quaternions`` (m, 4) T <- M (NaN rows: tool missing); ``sweep`` +1 / -1.
    """

    sweep: int
    times_s: np.ndarray
    modules_mm: np.ndarray
    frame_times_s: np.ndarray
    frame_numbers: np.ndarray
    positions_mm: np.ndarray
    quaternions: np.ndarray


@dataclass(frozen=True)
class LatencyEstimate:
    """The measured latency (s), the frames it rests on, their azimuth residual RMS (mrad, at
    the estimate) and the sweep's median turning rate (rad/s)."""

    latency_s: float
    frames_used: int
    residual_mrad: float
    rate_rad_s: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _hold_offsets(holds: Sequence[PoseObservation], reg: Registration
                  ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per sweep: the hold directions (sorted, rad) and the tip's azimuth offset there (rad)."""
    out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for s in (-1, 1):
        phis, offs = [], []
        for o in holds:
            if o.kind != "circle" or o.sweep != s:
                continue
            m = mean_pose(o)
            q = _quat_of(m.rotation)
            tip = reg.tip_in_base(m.position_mm, q)
            phis.append(o.phi_rad % (2 * math.pi))
            offs.append(float(_wrap(np.array(math.atan2(tip[1], tip[0]) - o.phi_rad))))
        if len(phis) >= 4:
            order = np.argsort(phis)
            out[s] = (np.asarray(phis)[order], np.asarray(offs)[order])
    return out


def _quat_of(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(R).as_quat(scalar_first=True)


def _offset_at(table: tuple[np.ndarray, np.ndarray], phi: np.ndarray) -> np.ndarray:
    """Periodic linear interpolation of the hold offsets at directions ``phi`` (rad)."""
    p, d = table
    return np.interp(phi % (2 * math.pi), np.concatenate([p - 2 * math.pi, p, p + 2 * math.pi]),
                     np.concatenate([d, d, d]))


def estimate_latency(motions: Sequence[SweepMotion], holds: Sequence[PoseObservation],
                     reg: Registration, zero_mm: Sequence[float], frame_rate_hz: float
                     ) -> LatencyEstimate:
    """The latency L (s) that dates the sweep's moving frames onto its encoders (module
    docstring). ``holds``: the sweep's pose observations (both sweep directions);
    ``reg``: its registration; ``zero_mm`` (4,) the zero the pattern is relative to."""
    offsets = _hold_offsets(holds, reg)
    zero = np.asarray(zero_mm, float)
    arrivals = [m.frame_times_s - m.frame_numbers / frame_rate_hz
                for m in motions if m.frame_times_s.size]
    if not arrivals:
        raise LatencyError("no tracker frame arrived while the sweep moved")
    m0 = float(min(np.min(a) for a in arrivals))
    segs = []
    for mo in motions:
        if mo.sweep not in offsets or mo.times_s.size < 3 or mo.frame_times_s.size == 0:
            continue
        q = mo.modules_mm - zero
        t = mo.times_s
        phi = np.unwrap(np.arctan2(q[:, 1] - q[:, 3], q[:, 0] - q[:, 2]))
        rate = np.gradient(phi, t)
        ok = np.all(np.isfinite(mo.positions_mm), axis=1) & np.all(np.isfinite(mo.quaternions),
                                                                    axis=1)
        if not ok.any():
            continue
        tips = reg.tip_in_base(mo.positions_mm[ok], mo.quaternions[ok])
        az = np.arctan2(tips[:, 1], tips[:, 0])
        segs.append((mo.sweep, t, phi, rate, mo.frame_numbers[ok] / frame_rate_hz + m0, az))
    if not segs:
        raise LatencyError("no moving segment with frames and holds on both sides")
    med_rate = float(np.median(np.concatenate([np.abs(s[3]) for s in segs])))
    if not med_rate > 0:
        raise LatencyError("the encoders did not turn during the sweep")

    def residuals(L: float) -> np.ndarray:
        out = []
        for sweep, t, phi, rate, t_nominal, az in segs:
            te = t_nominal - L
            use = (te >= t[0] + SKIP_S) & (te <= t[-1])
            if not use.any():
                continue
            pe = np.interp(te[use], t, phi)
            fast = np.abs(np.interp(te[use], t, rate)) >= MIN_RATE_SHARE * med_rate
            r = _wrap(az[use] - _offset_at(offsets[sweep], pe) - pe)
            out.append(r[fast])
        return np.concatenate(out) if out else np.zeros(0)

    def cost(L: float) -> float:
        r = residuals(L)
        if r.size < MIN_FRAMES:
            return math.inf
        med = float(np.median(r))
        mad = float(np.median(np.abs(r - med))) * 1.4826
        keep = np.abs(r - med) <= 3.0 * max(mad, 1e-5)
        return float(np.mean(r[keep] ** 2))

    grid = np.arange(SEARCH_S[0], SEARCH_S[1] + GRID_S / 2, GRID_S)
    costs = np.array([cost(float(L)) for L in grid])
    if not np.isfinite(costs).any():
        raise LatencyError(f"fewer than {MIN_FRAMES} frames while the sweep moved at speed")
    j = int(np.argmin(costs))
    lo, hi = grid[max(0, j - 1)], grid[min(len(grid) - 1, j + 1)]
    from scipy.optimize import minimize_scalar  # here: see calibration.registration

    best = float(minimize_scalar(cost, bounds=(lo, hi), method="bounded",
                                 options={"xatol": 1e-5}).x) if hi > lo else float(grid[j])
    if not SEARCH_S[0] + GRID_S < best < SEARCH_S[1] - GRID_S:
        raise LatencyError(f"the sweep's frames fit best at {best * 1e3:.1f} ms, the edge of the "
                           f"search ({SEARCH_S[0] * 1e3:g}-{SEARCH_S[1] * 1e3:g} ms): not a "
                           "measurement")
    r = residuals(best)
    return LatencyEstimate(latency_s=best, frames_used=int(r.size),
                           residual_mrad=float(np.sqrt(np.mean(r**2)) * 1e3),
                           rate_rad_s=med_rate)


def measured_latency_s(reg: Registration) -> float | None:
    """The latency (s) a registration's sweep measured, or None (not measured, or failed)."""
    v = (reg.extra.get("tracker_latency") or {}).get("latency_s")
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None


def with_measured_latency(rig: Any, reg: Registration) -> tuple[Any, str]:
    """``rig`` with ``tracker.latency_s`` set to the value ``reg``'s sweep measured, when it
    has one and ``calibration.use_measured_latency`` is on; and one line saying which was
    used (for the log and the report)."""
    given = float(rig.tracker.latency_s)
    lat = measured_latency_s(reg)
    if lat is None:
        why = (reg.extra.get("tracker_latency") or {}).get("error", "not measured")
        return rig, (f"tracker latency: {given * 1e3:.1f} ms from the rig file "
                     f"(tracker.latency_s; the sweep's measurement: {why})")
    if not rig.calibration.use_measured_latency:
        return rig, (f"tracker latency: {given * 1e3:.1f} ms from the rig file (measured "
                     f"{lat * 1e3:.1f} ms, calibration.use_measured_latency = false)")
    out = dataclasses.replace(rig, tracker=dataclasses.replace(rig.tracker, latency_s=lat))
    return out, (f"tracker latency: {lat * 1e3:.1f} ms measured in the registration sweep "
                 f"(rig file: {given * 1e3:.1f} ms)")
