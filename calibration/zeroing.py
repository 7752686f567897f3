"""Tendon zeroing and pretension: find where each tendon goes taut, set the straight-pose zero.

The tendons start with unknown slack. Each one is reeled in slowly, in small steps held until the
drive has reported its current (TPDO2 comes every few SYNCs), while the other three are slack.
The motor current is flat (no-load current) while the tendon is slack and rises with its tension
once it is taut. The rise is fitted by a line above the noise and extrapolated to zero rise: that
module position is the tendon's taut point. Current is used directly (mA), no force-per-amp.

Friction makes the current-position slope depend on the direction the tendon last slid, and it
changes over the first fraction of a mm of sliding. A coarse sweep of every tendon first does two
things: it finds each taut point roughly, and pulling and releasing tendon i slides its
antagonist i+2 towards its module, so the fine sweep of every tendon starts in the same, settled
friction state and its line runs straight down to the taut point.

The zero (straight pose, all four at the same configured pretension) is the taut point plus a
pretension offset in mm of module travel (pretension / tendon stiffness). The result holds
module positions in mm of the drives' encoder frame (+ = pulled in).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from calibration.rig_io import DEFAULT_MOVE_SPEED_MM_S, RigIO
from firmware_bridge.pdo_frames import CURRENT_EVERY_N_SYNC

__all__ = [
    "DEFAULT_PRETENSION_MM",
    "DEFAULT_RELEASE_MM",
    "DEFAULT_RISE_MA",
    "SweepStartsTautError",
    "TautFit",
    "ZeroingError",
    "ZeroingResult",
    "fit_taut_point",
    "zero_tendons",
]

log = logging.getLogger(__name__)

# want in the rig file as a [calibration] section (see the report of task H8)
DEFAULT_PRETENSION_MM = 0.2  # module travel past the taut point at the zero (0.5 N / 2.5 N/mm)
DEFAULT_RELEASE_MM = 3.0  # all tendons released this far below where they start
DEFAULT_RISE_MA = 15.0  # a sweep stops once the current rose this much above no-load
DEFAULT_MAX_TRAVEL_MM = 15.0  # a tendon not taut after this much reeling in is refused
RELEASE_SPEED_MM_S = 10.0  # moves between sweeps (slack tendons, no load)
COARSE_STEP_MM = 0.25
FINE_STEP_MM = 0.031  # not a round number: the whole-mA steps of the current fall at varied phases
FINE_START_BEFORE_MM = 0.35  # fine sweep start before the coarse taut point (> 5 fine steps
#                              plus the coarse sweep's error, ~0.1 mm)
FINE_RETRY_BACK_MM = 1.0  # a fine sweep that started taut is repeated from this far back
HOLD_TICKS = 11  # hold at the zero: longer than the current's TPDO period (10 SYNCs)
SETTLE_POINT_TICKS = 6  # per sweep point: the module settles this long before the current
#                         that counts is sampled (the next TPDO2 after it)
BASELINE_POINTS = 4  # first points of a sweep that give the no-load current
CURRENT_QUANTUM_MA = 1.0  # the drives report whole mA
FIT_FROM_SIGMA = 5.0  # fit points whose rise is beyond this many noise sigmas...
FIT_FROM_MA = 3.0  # ...and beyond this many mA (clear of the softened knee)
MIN_FIT_POINTS = 4


class ZeroingError(RuntimeError):
    """A tendon could not be zeroed; the message names the tendon and what to check."""


class SweepStartsTautError(ZeroingError):
    """A sweep's first points are not slack: it started past the taut point."""


@dataclass(frozen=True)
class TautFit:
    """Line fit of one sweep: current rise (mA) against module position (mm)."""

    taut_mm: float  # module position where the fitted rise is zero
    slope_ma_per_mm: float
    no_load_ma: float  # baseline current while slack
    noise_ma: float  # baseline noise (1 sigma, at least a quantum / sqrt(12))
    rms_ma: float  # fit residual RMS
    points: int  # points in the fit


def fit_taut_point(positions_mm: Sequence[float] | np.ndarray,
                   currents_ma: Sequence[float] | np.ndarray, *, tendon: int = 0,
                   fit_from_ma: float = FIT_FROM_MA, fit_to_ma: float = math.inf,
                   min_points: int = MIN_FIT_POINTS) -> TautFit:
    """Taut point of one sweep (positions ascending, mm; currents mA; at least the first
    ``BASELINE_POINTS`` slack). Raises ZeroingError naming ``tendon`` (1-4) when the sweep
    starts taut, never rises, or has too few points above the noise."""
    q = np.asarray(positions_mm, dtype=float)
    i_ma = np.asarray(currents_ma, dtype=float)
    name = f"tendon {tendon}" if tendon else "sweep"
    if q.shape != i_ma.shape or q.ndim != 1:
        raise ZeroingError(f"{name}: positions and currents must be equal-length 1-D arrays, "
                           f"got {q.shape} and {i_ma.shape}")
    min_points = max(2, int(min_points))
    if q.size < BASELINE_POINTS + min_points:
        if q.size >= 2 and float(i_ma[-1] - i_ma[0]) > 2.0 * CURRENT_QUANTUM_MA:
            raise SweepStartsTautError(
                f"{name}: the current rose {i_ma[-1] - i_ma[0]:.0f} mA within the first "
                f"{q.size} points ({q[0]:.2f} -> {q[-1]:.2f} mm): the tendon is taut at the start "
                "of the sweep; take any load off the tip and release it further (calibration "
                "release_mm)")
        raise ZeroingError(f"{name}: {q.size} sweep points, need at least "
                           f"{BASELINE_POINTS + min_points}")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(i_ma))):
        raise ZeroingError(f"{name}: sweep has non-finite positions or currents")
    if np.any(np.diff(q) <= 0):
        raise ZeroingError(f"{name}: sweep positions must increase")
    base = i_ma[:BASELINE_POINTS]
    no_load = float(np.median(base))
    # noise from successive differences: a ramp (taut start) must not read as noise
    d = np.diff(base)
    noise = max(1.4826 * float(np.median(np.abs(d - np.median(d)))) / math.sqrt(2.0),
                CURRENT_QUANTUM_MA / math.sqrt(12.0))
    # a slack start is flat: its points differ by noise, not by a slope
    if float(base[-1] - base[0]) > max(6.0 * noise, 2.0 * CURRENT_QUANTUM_MA):
        raise SweepStartsTautError(
            f"{name}: the current already rises at the start of the sweep ({base[0]:.1f} -> "
            f"{base[-1]:.1f} mA over the first {BASELINE_POINTS} points): the tendon is taut "
            "there; release it further (calibration release_mm)")
    rise = i_ma - no_load
    threshold = max(fit_from_ma, FIT_FROM_SIGMA * noise)
    above = np.flatnonzero(rise >= threshold)
    if above.size == 0:
        raise ZeroingError(f"{name}: the current never rose {threshold:.1f} mA above no-load "
                           f"({no_load:.1f} mA) up to {q[-1]:.2f} mm: is the tendon attached to "
                           "its module, is the module moving, does the drive report current?")
    first = int(above[0])
    sel = np.arange(first, q.size)
    sel = sel[rise[sel] <= fit_to_ma]
    if sel.size < min_points:
        raise ZeroingError(f"{name}: only {sel.size} points above the noise; need "
                           f"{min_points} (reel in further or use smaller steps)")
    slope, icept = np.polyfit(q[sel], rise[sel], 1)
    if not slope > 0:
        raise ZeroingError(f"{name}: current does not increase with reeling in (slope "
                           f"{slope:.3g} mA/mm): check the module direction and the drive's "
                           "current reading")
    taut = float(-icept / slope)
    if taut < q[BASELINE_POINTS - 1]:
        raise SweepStartsTautError(
            f"{name}: the fitted taut point {taut:.3f} mm lies among the first "
            f"{BASELINE_POINTS} points, which should be slack: the tendon is taut there; "
            "release it further (calibration release_mm)")
    resid = rise[sel] - (slope * q[sel] + icept)
    return TautFit(taut_mm=taut, slope_ma_per_mm=float(slope),
                   no_load_ma=no_load, noise_ma=noise,
                   rms_ma=float(np.sqrt(np.mean(resid**2))), points=int(sel.size))


@dataclass(frozen=True)
class ZeroingResult:
    """Tendon zeroing: per tendon (index 0 = tendon 1) module positions in mm (encoder frame).

    ``zero_mm`` = ``taut_mm`` + ``pretension_mm``: the straight pose with equal pretension.
    """

    taut_mm: tuple[float, ...]
    zero_mm: tuple[float, ...]
    pretension_mm: float
    slope_ma_per_mm: tuple[float, ...]
    no_load_ma: tuple[float, ...]
    fit_rms_ma: tuple[float, ...]
    fit_points: tuple[int, ...]
    coarse_taut_mm: tuple[float, ...]
    current_at_zero_ma: tuple[float, ...]  # measured at the zero, a check of equal pretension
    duration_s: float  # robot time of the routine

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (lists of floats)."""
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ZeroingResult:
        """Inverse of ``to_dict``; refuses missing keys and wrong lengths by name."""
        kw: dict[str, Any] = {}
        for f in cls.__dataclass_fields__.values():
            if f.name not in data:
                raise ValueError(f"zeroing result: key {f.name!r} missing")
            v = data[f.name]
            if f.name in ("pretension_mm", "duration_s"):
                kw[f.name] = float(v)
            else:
                if not isinstance(v, (list, tuple)) or len(v) != 4:
                    raise ValueError(f"zeroing result: {f.name} must be 4 values, got {v!r}")
                kw[f.name] = tuple(int(x) if f.name == "fit_points" else float(x) for x in v)
        return cls(**kw)


def _settle_and_sample(io: RigIO, i: int) -> None:
    """Hold ``SETTLE_POINT_TICKS`` ticks, then until drive i's next current (TPDO2) arrives,
    so that every point's current is sampled the same time after its step whatever the TPDO2's
    phase. Raises ZeroingError when the current does not come."""
    drives = io.drives
    for _ in range(SETTLE_POINT_TICKS - 1):
        io.tick(None)
    for _ in range(3 * CURRENT_EVERY_N_SYNC):
        io.tick(None)
        if drives.current_age[i] == 0:
            return
    raise ZeroingError(f"tendon {i + 1}: drive {drives.node_ids[i]} sent no current (TPDO2) "
                       f"for {3 * CURRENT_EVERY_N_SYNC} cycles")


def _sweep(io: RigIO, base: np.ndarray, i: int, start: float, step: float, rise_ma: float,
           max_travel_mm: float, speed: float) -> tuple[np.ndarray, np.ndarray]:
    """Reel tendon i in from ``start`` in steps, others at ``base``; stop ``rise_ma`` above the
    first point's current. Returns (encoder positions, currents) at the end of each hold."""
    q = base.copy()
    q[i] = start
    io.move_to(q, speed)
    pos: list[float] = []
    cur: list[float] = []
    k = 0
    while True:
        q[i] = start + k * step
        if q[i] > start + max_travel_mm or q[i] > io.position_max_mm:
            raise ZeroingError(
                f"tendon {i + 1}: no tension after reeling in {q[i] - step - start:.1f} mm "
                f"(to {q[i] - step:.2f} mm): is the tendon attached, does drive "
                f"{io.drives.node_ids[i]} report its current?")
        io.tick(q)
        _settle_and_sample(io, i)
        pos.append(float(io.position_mm[i]))
        cur.append(float(io.current_ma[i]))
        k += 1
        if len(cur) > BASELINE_POINTS and cur[-1] - float(np.median(cur[:BASELINE_POINTS])) \
                >= rise_ma:
            break
    q[i] = base[i]
    io.move_to(q, speed)
    return np.array(pos), np.array(cur)


def zero_tendons(io: RigIO, *, pretension_mm: float = DEFAULT_PRETENSION_MM,
                 release_mm: float = DEFAULT_RELEASE_MM, rise_ma: float = DEFAULT_RISE_MA,
                 max_travel_mm: float = DEFAULT_MAX_TRAVEL_MM,
                 speed_mm_s: float | None = None) -> ZeroingResult:
    """Find every tendon's taut point and move to the zero (straight pose, pretensioned).

    Releases all tendons ``release_mm`` below where they stand, sweeps each (coarse, then fine),
    and ends holding the zero. Raises ZeroingError naming the tendon on failure.
    """
    for key, v, lo, hi in (("pretension_mm", pretension_mm, 0.0, 5.0),
                           ("release_mm", release_mm, 0.2, 20.0),
                           ("rise_ma", rise_ma, 2.0, 5000.0),
                           ("max_travel_mm", max_travel_mm, 0.5, 100.0)):
        if not (math.isfinite(v) and lo <= v <= hi):
            raise ZeroingError(f"{key} = {v!r} is out of range: allowed [{lo:g}, {hi:g}]")
    speed = RELEASE_SPEED_MM_S if speed_mm_s is None else speed_mm_s
    t0 = io.ticks
    io.tick(None)
    base = io.position_mm - release_mm
    io.move_to(base, speed)
    coarse = []
    for i in range(4):
        pos, cur = _sweep(io, base, i, float(base[i]), COARSE_STEP_MM, rise_ma, max_travel_mm,
                          speed)
        coarse.append(fit_taut_point(pos, cur, tendon=i + 1, min_points=2).taut_mm)
    fits = []
    for i in range(4):
        # far enough before the knee for the fine sweep's own slack baseline
        start = max(float(base[i]), coarse[i] - FINE_START_BEFORE_MM)
        pos, cur = _sweep(io, base, i, start, FINE_STEP_MM, rise_ma, max_travel_mm, speed)
        try:
            fits.append(fit_taut_point(pos, cur, tendon=i + 1))
        except SweepStartsTautError as exc:
            if start <= base[i]:
                raise
            # the coarse point was late (friction): once more from further back
            log.warning("%s; repeating the fine sweep from %.2f mm", exc, start)
            start = max(float(base[i]), start - FINE_RETRY_BACK_MM)
            pos, cur = _sweep(io, base, i, start, FINE_STEP_MM, rise_ma, max_travel_mm, speed)
            fits.append(fit_taut_point(pos, cur, tendon=i + 1))
    taut = np.array([f.taut_mm for f in fits])
    zero = taut + pretension_mm
    # all four reach taut together and pretension together: the pose stays straight
    io.move_to(taut - FINE_START_BEFORE_MM, speed)
    io.move_to(zero, min(speed, DEFAULT_MOVE_SPEED_MM_S))
    io.hold(HOLD_TICKS * io.cycle_s * 2)
    return ZeroingResult(
        taut_mm=tuple(float(x) for x in taut),
        zero_mm=tuple(float(x) for x in zero),
        pretension_mm=float(pretension_mm),
        slope_ma_per_mm=tuple(f.slope_ma_per_mm for f in fits),
        no_load_ma=tuple(f.no_load_ma for f in fits),
        fit_rms_ma=tuple(f.rms_ma for f in fits),
        fit_points=tuple(f.points for f in fits),
        coarse_taut_mm=tuple(float(c) for c in coarse),
        current_at_zero_ma=tuple(float(c) for c in io.current_ma),
        duration_s=(io.ticks - t0) * io.cycle_s,
    )
