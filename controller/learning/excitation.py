"""Persistent excitation of a learning loop while the model is far off.

A data cache pool recorded along one curve says how the inverse kinematics map behaves on that
curve and nothing about the map across it. When the model misses the path by millimetres (a new
payload, the de novo start), the pool lies on a curve that far from the path, and the update
must extrapolate across to the path with the old model's gradient: under the 50 g loads that
left 10-17 % of the miss after an update (docs/experiments.md, "What limits the loads'
LMVDPE"). Here, while the model misses by more than ``above_mm``, the desired point is moved
by

    e(t) = -aim * m + a * sin(2 pi t / period) * n,   a = min(gain * |m|, max_mm)

with m the model's mean signed miss (filtered tip minus the setpoint commanded, excitation
included) over the last trajectory points, |m| its mean length (``WINDOW`` points), and n the
path's normal. The first term (the aim, at most ``max_mm``) moves the setpoint to where the
model's miss says the path is, so that the tip lands about the path and the pool holds pairs on
it; the second sweeps a band across it, so that the pool also says how the map changes across
the path.

The aim has two stages. While it is unproven it uses the window's mean and ``max_mm``, and
the sweep runs. Once it has been on for ``AIM_JUDGED_AFTER`` points and the tip comes within
``AIM_SHOWN_BELOW`` x the miss of the path (``aim_shown``: the model is off in place, not in
shape, as a free-space model under a new payload), m is the window's straight-line trend
extrapolated ``AIM_LEAD`` points ahead (the mean lags a miss that turns along the path), the
aim may reach ``aim_max_mm``, and the sweep stops (a = 0): the pool then lies on the path
itself, and swept pairs would only add the drives' and the backbone's response to a 1 Hz sweep
and friction's reversals, which the smooth path does not have. Measured on the suite's 18
load sessions (docs/controller.md, "The aim shown"): under the pulley load the first loop's
tip went from 6.4-11.9 to 1.3-7.7 mm off the path, and the next loop's MVDPE from 0.97 to
0.88 mm on average. A de novo model is wrong in shape; its aim is stopped (below) or stays
unproven, and the sweep goes on (shown at 0.5 x the miss, a de novo aim on the default 20 s loop
was shown and its second loop went 52 mm off the path).

The miss is the model's own, measured against the setpoint it was given, so the excitation does
not feed itself, and stops by itself once the model is within ``above_mm``: the loops near the
threshold are never excited, and an excited loop never ends learning (its tip on the path is
the excitation's doing, not the model's; ``QualityMonitor.end_loop``). The misses are forgotten
when new weights are adopted (the old model's miss says nothing about the new one). The
monitor keeps measuring against the trajectory's points. The loop never lets the excitation
take the desired point out of the workspace or the model's output beyond the modules' travel
(the safety filter would hold that, and 25 holds stop the run): such a tick follows the path
(``dropped_ticks``, ``ControlLoop._command``).

Units: mm, s, frame B. Nothing allocates per tick.
"""

from __future__ import annotations

import math

import numpy as np

from controller.rig_config import RigConfig
from controller.trajectories import Trajectory

__all__ = ["AIM_JUDGED_AFTER", "AIM_SHOWN_BELOW", "AIM_WORKS_BELOW", "WINDOW", "Excitation",
           "path_normals"]

WINDOW = 5  # trajectory points the miss is averaged over (0.5 s at 10 s per 100-point loop)
_NO_MISSES = (0.0,) * WINDOW
#: a shown aim predicts the miss this many trajectory points past the window's newest (the aim
#: set at a point holds until the next one)
AIM_LEAD = 1.0
_MID = 0.5 * (WINDOW - 1)
_SXX = sum((j - _MID) ** 2 for j in range(WINDOW))
#: the aim is stopped for a model once the tip's mean distance to the path exceeds this share of
#: the model's mean miss (in the loads' first loops 0.15-0.27; where the model is wrong in shape,
#: the aimed setpoint leaves the region the model knows and the tip went 110 mm off the path)
AIM_WORKS_BELOW = 0.5
#: ... judged once the aim has been on this many points (the window, and the tip's way to the
#: moved setpoint: in transit the ratio is ~0.5 whatever the model)
AIM_JUDGED_AFTER = 2 * WINDOW
#: ... and shown to work once the tip's mean distance to the path is below this share of the
#: miss (the loads' first loops 0.15-0.27; a de novo model on the default 20 s loop, whose aim
#: should not be trusted with the trend, the wider cap and no sweep, 0.48)
AIM_SHOWN_BELOW = 0.35


def path_normals(points: np.ndarray, closed: bool = True) -> np.ndarray:
    """Unit normals (N, 2) of a path at its points (the tangent from the two neighbours,
    turned +90 degrees; an open path's ends take their one neighbour); a point whose
    neighbours coincide gets (0, 0)."""
    p = np.asarray(points, dtype=float)
    tangent = np.roll(p, -1, axis=0) - np.roll(p, 1, axis=0)
    if not closed and len(p) >= 2:
        tangent[0] = p[1] - p[0]
        tangent[-1] = p[-1] - p[-2]
    length = np.hypot(tangent[:, 0], tangent[:, 1])
    normals = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    ok = length > 1e-9
    normals[ok] /= length[ok, None]
    normals[~ok] = 0.0
    return normals


class Excitation:
    """The excitation of one run's trajectory; ``gain`` 0 turns it off."""

    def __init__(self, trajectory: Trajectory, gain: float, above_mm: float, max_mm: float,
                 period_s: float, aim: float = 0.0, aim_max_mm: float | None = None) -> None:
        aim_max_mm = max_mm if aim_max_mm is None else aim_max_mm
        if not (gain >= 0 and above_mm >= 0 and max_mm >= 0 and period_s > 0 and aim >= 0
                and aim_max_mm >= 0):
            raise ValueError(f"excitation gain {gain}, above {above_mm} mm, max {max_mm} mm, "
                             f"period {period_s} s, aim {aim}, aim max {aim_max_mm} mm: need "
                             "gain, above, max, aim, aim max >= 0 and period > 0")
        self.aim_max_mm = float(aim_max_mm)
        self.gain = float(gain)
        self.aim = float(aim)
        self.above_mm = float(above_mm)
        self.max_mm = float(max_mm)
        self.omega = 2.0 * math.pi / float(period_s)
        self.sample_period_s = trajectory.sample_period_s
        self.n_points = trajectory.n_points
        if self.gain > 0.0:
            normals = path_normals(trajectory.points, trajectory.closed)
            self._nx = tuple(float(v) for v in normals[:, 0])
            self._ny = tuple(float(v) for v in normals[:, 1])
        self._misses = list(_NO_MISSES)  # a ring; slots not yet written since reset hold 0
        self._miss_x = list(_NO_MISSES)  # the signed misses (tip - setpoint), same ring
        self._miss_y = list(_NO_MISSES)
        self._path_errors = list(_NO_MISSES)  # the tip against the path's point, same ring
        self._n = 0  # misses recorded (the window is full from WINDOW on)
        self._aiming = True  # False once the aim took the tip farther off (until reset)
        self._aimed_points = 0  # points recorded with the aim on since reset
        self.aim_shown = False  # the aim has put the tip near the path for this model
        self.amplitude_mm = 0.0  # gain x the miss (capped); > 0: excited
        self.aim_x_mm = 0.0  # the sweep's centre, off the path (mm)
        self.aim_y_mm = 0.0
        self.excited_points = 0  # trajectory points measured while excited (for the summary)
        self.aim_stops = 0  # models whose aim was stopped for taking the tip farther off
        self.aims_shown = 0  # models whose aim was shown to work
        #: ticks the loop followed the path instead, because the swept point was outside the
        #: workspace or the model's output there beyond the travel (ControlLoop._command)
        self.dropped_ticks = 0

    @classmethod
    def from_rig(cls, rig: RigConfig, trajectory: Trajectory | object) -> Excitation:
        """The rig's excitation of ``trajectory``; off for anything else, streamed targets
        (``controller.loop.target_stream``: the sweep needs the path's normals, and the
        sender, not the loop, keeps the path)."""
        lc = rig.learning
        if not isinstance(trajectory, Trajectory):
            return cls(trajectory, 0.0, lc.excitation_above_mm, lc.excitation_max_mm,
                       lc.excitation_period_s)
        return cls(trajectory, lc.excitation_gain, lc.excitation_above_mm,
                   lc.excitation_max_mm, lc.excitation_period_s, lc.excitation_aim,
                   lc.excitation_aim_max_mm)

    @property
    def enabled(self) -> bool:
        return self.gain > 0.0

    @property
    def sweep_mm(self) -> float:
        """The sweep's amplitude (mm): ``amplitude_mm``, 0 while a shown aim is on."""
        return 0.0 if self.aim_shown and self._aiming else self.amplitude_mm

    def reset(self) -> None:
        """Forget the misses (new weights came in, or the switch to application)."""
        self._misses[:] = _NO_MISSES
        self._miss_x[:] = _NO_MISSES
        self._miss_y[:] = _NO_MISSES
        self._path_errors[:] = _NO_MISSES
        self._n = 0
        self._aiming = True
        self._aimed_points = 0
        self.aim_shown = False
        self.amplitude_mm = 0.0
        self.aim_x_mm = self.aim_y_mm = 0.0

    def record_miss(self, tip_x: float, tip_y: float, cmd_x: float, cmd_y: float,
                    path_x: float, path_y: float) -> None:
        """At a trajectory point: the filtered tip against the setpoint commanded and against
        the path's point (mm); sets the amplitude and the aim for the ticks that follow.

        The aim assumes the model's miss changes little across the path. Where the model is far
        off in shape, not only in place (the de novo model after its first update), moving the
        setpoint back takes it where the model knows nothing, and the tip can go farther off:
        once the tip's mean distance to the path exceeds ``AIM_WORKS_BELOW`` x the mean miss
        over the window (judged after ``AIM_JUDGED_AFTER`` aimed points), the aim is stopped
        for this model (``aim_stops``; the sweep goes on). Once it is below
        ``AIM_SHOWN_BELOW`` x the miss, it is shown (``aim_shown``): the trend, ``aim_max_mm``
        and no sweep (module docstring)."""
        if self.amplitude_mm > 0.0:
            self.excited_points += 1
        slot = self._n % WINDOW
        dx, dy = tip_x - cmd_x, tip_y - cmd_y
        self._misses[slot] = math.hypot(dx, dy)
        self._miss_x[slot] = dx
        self._miss_y[slot] = dy
        self._path_errors[slot] = math.hypot(tip_x - path_x, tip_y - path_y)
        self._n += 1
        # the slots not yet written hold 0.0, so the sum is that of the misses held (no slice:
        # nothing allocated per point)
        held = min(self._n, WINDOW)
        miss = sum(self._misses) / held
        if self._aiming and (self.aim_x_mm or self.aim_y_mm):
            self._aimed_points += 1
            if self._aimed_points > AIM_JUDGED_AFTER:
                off_path = sum(self._path_errors) / held
                if off_path > AIM_WORKS_BELOW * miss:
                    self._aiming = False
                    self.aim_stops += 1
                elif not self.aim_shown and off_path < AIM_SHOWN_BELOW * miss:
                    self.aim_shown = True
                    self.aims_shown += 1
        if miss <= self.above_mm:
            self.amplitude_mm = self.aim_x_mm = self.aim_y_mm = 0.0
            return
        self.amplitude_mm = min(self.gain * miss, self.max_mm)
        if not self._aiming:
            self.aim_x_mm = self.aim_y_mm = 0.0
            return
        cap = self.max_mm
        if self.aim_shown:  # the model is off in place, not in shape: no sweep (sweep_mm)
            cap = self.aim_max_mm
            ax = -self.aim * self._predicted(self._miss_x)
            ay = -self.aim * self._predicted(self._miss_y)
        else:
            ax = -self.aim * sum(self._miss_x) / held
            ay = -self.aim * sum(self._miss_y) / held
        scale = min(1.0, cap / max(math.hypot(ax, ay), 1e-12))
        self.aim_x_mm = ax * scale
        self.aim_y_mm = ay * scale

    def _predicted(self, ring: list[float]) -> float:
        """The signed miss (mm) at ``AIM_LEAD`` points past the full window's newest: the
        least-squares line through the window's misses, extrapolated. The window's mean alone
        lags a miss that turns along the path by half the window, and under the pulley load
        (a 44 mm miss turning once per loop) that left the tip 6-12 mm off the path."""
        num = 0.0
        for j in range(WINDOW):  # j = 0 the oldest point of the window
            num += (j - _MID) * ring[(self._n - WINDOW + j) % WINDOW]
        return sum(ring) / WINDOW + num / _SXX * (_MID + AIM_LEAD)

    def apply(self, t_s: float, xy: np.ndarray) -> None:
        """Add the excitation at trajectory time ``t_s`` (s) to the desired point ``xy`` (2,)
        in place (nothing when the amplitude is 0)."""
        a = self.amplitude_mm
        if a <= 0.0:
            return
        k = int(t_s / self.sample_period_s) % self.n_points
        w = self.sweep_mm * math.sin(self.omega * t_s)
        xy[0] += self.aim_x_mm + w * self._nx[k]
        xy[1] += self.aim_y_mm + w * self._ny[k]
