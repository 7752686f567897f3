"""Online-learning quality monitor (Duan et al. 2025, sec. 2.3, Fig. 5, with sec. 3's semantics).

Per completed trajectory loop it computes RMVDPE, the mean x-y distance in frame B between the
desired tip points and the filtered measured tip, in percent of the robot length (the functions
of :mod:`controller.metrics`), and decides the mode for the next loop. The paper's experiments
learn until the RMVDPE of a loop reaches the threshold and then apply the model open loop
(sec. 3.1.1: "online learning was halted when the relative MVDPE reached a threshold of 1%");
its sec. 2.3 text states the comparison the other way round, which its experiments contradict.

Hysteresis, with T = ``threshold_pct`` and b = ``band_pct``, R = the loop's RMVDPE:

* LEARNING -> APPLICATION when R < T - b;
* APPLICATION -> LEARNING when R > T + b;
* otherwise, and when R is not finite (no measured point in the loop), the mode is kept.

With b = 0 this is exactly "learning while R >= T, application once R < T". The run starts in
LEARNING (or stays in APPLICATION throughout when learning is disabled).

A loop the excitation shaped (``end_loop(excited=True)``: some of its setpoints were moved off the
path, :mod:`controller.learning.excitation`) does not end learning: its RMVDPE is not the model's
feed-forward tracking of the path. For such a loop the model's own miss, the tip against the
setpoint it was given at each point (``model_mvdpe_mm``), is what says how far off the model
was; in an unexcited loop the setpoint is the point, and the two are the same.

Per tick, :meth:`QualityMonitor.add_point` stores one trajectory point into preallocated buffers
(no allocation); :meth:`QualityMonitor.end_loop` runs once per loop and allocates (the metrics):
about 0.1 ms when every point came with its desired z (``z_d``, e.g. ``kinematics.z_exact`` of
the trajectory's points computed once before the run), several times more without (z is then
solved per point by bisection). Run it off the loop thread if even that is too long.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.metrics import LoopMetrics, trajectory_metrics
from controller.modes import Mode
from controller.rig_config import LearningConfig, RigConfig

__all__ = ["LoopRecord", "Mode", "MonitorError", "QualityMonitor", "next_mode"]


class MonitorError(ValueError):
    """A bad argument to the quality monitor."""


def next_mode(mode: Mode, rmvdpe_pct: float, threshold_pct: float, band_pct: float) -> Mode:
    """The mode after a loop with ``rmvdpe_pct`` (see the module's hysteresis rules)."""
    if not math.isfinite(rmvdpe_pct):
        return mode
    if mode is Mode.LEARNING and rmvdpe_pct < threshold_pct - band_pct:
        return Mode.APPLICATION
    if mode is Mode.APPLICATION and rmvdpe_pct > threshold_pct + band_pct:
        return Mode.LEARNING
    return mode


@dataclass(frozen=True)
class LoopRecord:
    """One completed loop: its metrics and the mode before and after the decision."""

    index: int  # 0-based loop number of the run
    metrics: LoopMetrics
    mode_before: Mode
    mode_after: Mode
    excited: bool = False  # some setpoints of the loop carried the excitation
    model_mvdpe_mm: float = math.nan  # mean x-y distance, tip against the setpoint given
    model_max_vdpe_mm: float = math.nan  # its largest

    @property
    def rmvdpe_pct(self) -> float:
        """The loop's RMVDPE, percent of the robot length."""
        return self.metrics.rmvdpe_pct

    @property
    def switched(self) -> bool:
        """True when the mode changed after this loop."""
        return self.mode_before is not self.mode_after


class QualityMonitor:
    """RMVDPE per trajectory loop and the learning / application mode with hysteresis.

    ``length_mm``: robot length s (base of the relative error); ``points_per_loop``: points of
    one trajectory loop (the buffer size).
    """

    def __init__(self, learning: LearningConfig, length_mm: float, points_per_loop: int, *,
                 learning_enabled: bool = True) -> None:
        if isinstance(points_per_loop, bool) or not isinstance(points_per_loop, int) \
                or points_per_loop < 1:
            raise MonitorError(f"points_per_loop = {points_per_loop!r}: expected a whole "
                               "number >= 1")
        if not (isinstance(length_mm, (int, float)) and math.isfinite(length_mm)
                and length_mm > 0):
            raise MonitorError(f"length_mm = {length_mm!r}: must be a positive number")
        self.threshold_pct = float(learning.threshold_pct)
        self.band_pct = float(learning.band_pct)
        if self.band_pct >= self.threshold_pct:
            raise MonitorError(f"band_pct = {self.band_pct} must be below threshold_pct = "
                               f"{self.threshold_pct} (else application mode is unreachable)")
        self.length_mm = float(length_mm)
        self.points_per_loop = points_per_loop
        self.learning_enabled = bool(learning_enabled)
        self.mode = Mode.LEARNING if learning_enabled else Mode.APPLICATION
        self.history: list[LoopRecord] = []
        self._desired = np.empty((points_per_loop, 2))
        self._setpoint = np.empty((points_per_loop, 2))
        self._measured = np.empty((points_per_loop, 3))
        self._desired_z = np.empty(points_per_loop)
        self._n = 0
        self._z_given = True

    @classmethod
    def from_rig(cls, rig: RigConfig, points_per_loop: int, *,
                 learning_enabled: bool = True) -> QualityMonitor:
        """A monitor with the rig's learning settings and robot length."""
        return cls(rig.learning, rig.robot.length_mm, points_per_loop,
                   learning_enabled=learning_enabled)

    @property
    def points(self) -> int:
        """Points stored for the current loop."""
        return self._n

    @property
    def loop_complete(self) -> bool:
        """True when the current loop holds ``points_per_loop`` points."""
        return self._n >= self.points_per_loop

    def add_point(self, x_d: float, y_d: float, measured: np.ndarray,
                  z_d: float = math.nan, setpoint_x: float = math.nan,
                  setpoint_y: float = math.nan) -> bool:
        """Store desired (x_d, y_d) and the filtered measured tip (3,) in mm, frame B (NaN when
        the tracker is lost: the point counts as missing). ``z_d`` (mm), when given for every
        point of the loop, lifts the desired point for the 3-D error; otherwise z comes from the
        constant-curvature model. ``setpoint_x``, ``setpoint_y`` (mm): what the model was given
        there, when not the point itself (an excited loop; NaN: the point). Returns True when
        the loop is now complete."""
        n = self._n
        if n >= self.points_per_loop:
            raise MonitorError(f"loop already holds {n} points: call end_loop() first")
        self._desired[n, 0] = x_d
        self._desired[n, 1] = y_d
        sp = self._setpoint
        excited = setpoint_x == setpoint_x  # not NaN
        sp[n, 0] = setpoint_x if excited else x_d
        sp[n, 1] = setpoint_y if excited else y_d
        m = self._measured
        m[n, 0] = measured.item(0)  # .item: no numpy scalar objects per tick
        m[n, 1] = measured.item(1)
        m[n, 2] = measured.item(2)
        self._desired_z[n] = z_d
        if z_d != z_d:  # NaN
            self._z_given = False
        self._n = n + 1
        return self._n >= self.points_per_loop

    def end_loop(self, *, excited: bool = False) -> LoopRecord:
        """Metrics of the stored points (a whole loop, or the part of the last one), the mode
        decision (an ``excited`` loop does not end learning), and a new entry in
        :attr:`history`. Allocates: call it once per loop."""
        n = self._n
        if n == 0:
            raise MonitorError("end_loop() with no points stored")
        z = self._desired_z[:n].copy() if self._z_given else None
        tm = trajectory_metrics(self._desired[:n].copy(), self._measured[:n].copy(), n,
                                self.length_mm, desired_z=z)
        lm = tm.loops[0]
        miss = np.hypot(*(self._measured[:n, :2] - self._setpoint[:n]).T)
        miss = miss[np.isfinite(miss)]
        model_mean = float(miss.mean()) if miss.size else math.nan
        model_max = float(miss.max()) if miss.size else math.nan
        before = self.mode
        after = (next_mode(before, lm.rmvdpe_pct, self.threshold_pct, self.band_pct)
                 if self.learning_enabled else Mode.APPLICATION)
        if excited and before is Mode.LEARNING:
            after = Mode.LEARNING
        rec = LoopRecord(len(self.history), lm, before, after, bool(excited), model_mean,
                         model_max)
        self.history.append(rec)
        self.mode = after
        self._n = 0
        self._z_given = True
        return rec

    def discard_loop(self) -> None:
        """Drop the points stored for the current loop (an aborted loop: no decision)."""
        self._n = 0
        self._z_given = True

    def rmvdpe_history(self) -> np.ndarray:
        """(loops,) RMVDPE of every completed loop, percent."""
        return np.array([r.rmvdpe_pct for r in self.history], dtype=float)
