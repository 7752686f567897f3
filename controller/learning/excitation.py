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
path's normal. The first term (at most ``max_mm``) moves the setpoint to where the model's miss
says the path is, so that the tip lands about the path and the pool holds pairs on it; the
second sweeps a band across it, so that the pool also says how the map changes across the path.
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

__all__ = ["AIM_JUDGED_AFTER", "AIM_WORKS_BELOW", "WINDOW", "Excitation", "path_normals"]

WINDOW = 5  # trajectory points the miss is averaged over (0.5 s at 10 s per 100-point loop)
_NO_MISSES = (0.0,) * WINDOW
#: the aim is stopped for a model once the tip's mean distance to the path exceeds this share of
#: the model's mean miss (in the loads' first loops 0.15-0.27; where the model is wrong in shape,
#: the aimed setpoint leaves the region the model knows and the tip went 110 mm off the path)
AIM_WORKS_BELOW = 0.5
#: ... judged once the aim has been on this many points (the window, and the tip's way to the
#: moved setpoint: in transit the ratio is ~0.5 whatever the model)
AIM_JUDGED_AFTER = 2 * WINDOW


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
                 period_s: float, aim: float = 0.0) -> None:
        if not (gain >= 0 and above_mm >= 0 and max_mm >= 0 and period_s > 0 and aim >= 0):
            raise ValueError(f"excitation gain {gain}, above {above_mm} mm, max {max_mm} mm, "
                             f"period {period_s} s, aim {aim}: need gain, above, max, aim >= 0 "
                             "and period > 0")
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
        self.amplitude_mm = 0.0  # what apply() adds now
        self.aim_x_mm = 0.0  # the sweep's centre, off the path (mm)
        self.aim_y_mm = 0.0
        self.excited_points = 0  # trajectory points measured while excited (for the summary)
        self.aim_stops = 0  # models whose aim was stopped for taking the tip farther off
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
                   lc.excitation_max_mm, lc.excitation_period_s, lc.excitation_aim)

    @property
    def enabled(self) -> bool:
        return self.gain > 0.0

    def reset(self) -> None:
        """Forget the misses (new weights came in, or the switch to application)."""
        self._misses[:] = _NO_MISSES
        self._miss_x[:] = _NO_MISSES
        self._miss_y[:] = _NO_MISSES
        self._path_errors[:] = _NO_MISSES
        self._n = 0
        self._aiming = True
        self._aimed_points = 0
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
        for this model (``aim_stops``; the sweep goes on)."""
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
            if (self._aimed_points > AIM_JUDGED_AFTER
                    and sum(self._path_errors) / held > AIM_WORKS_BELOW * miss):
                self._aiming = False
                self.aim_stops += 1
        if miss <= self.above_mm:
            self.amplitude_mm = self.aim_x_mm = self.aim_y_mm = 0.0
            return
        self.amplitude_mm = min(self.gain * miss, self.max_mm)
        if not self._aiming:
            self.aim_x_mm = self.aim_y_mm = 0.0
            return
        ax = -self.aim * sum(self._miss_x) / held
        ay = -self.aim * sum(self._miss_y) / held
        scale = min(1.0, self.max_mm / max(math.hypot(ax, ay), 1e-12))
        self.aim_x_mm = ax * scale
        self.aim_y_mm = ay * scale

    def apply(self, t_s: float, xy: np.ndarray) -> None:
        """Add the excitation at trajectory time ``t_s`` (s) to the desired point ``xy`` (2,)
        in place (nothing when the amplitude is 0)."""
        a = self.amplitude_mm
        if a <= 0.0:
            return
        k = int(t_s / self.sample_period_s) % self.n_points
        w = a * math.sin(self.omega * t_s)
        xy[0] += self.aim_x_mm + w * self._nx[k]
        xy[1] += self.aim_y_mm + w * self._ny[k]
