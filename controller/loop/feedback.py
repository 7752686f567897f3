"""Closed-loop correction of the learned feed-forward through the forward model's Jacobian.

The inverse model (CCMINN) gives the feed-forward cable lengths l_ff for the desired tip; the
tracker gives the Kalman-filtered tip. :class:`FeedbackCorrector` adds a correction dl (mm of
cable length) to l_ff, per tick, computed from the task-space error in the base frame B,

    e = desired_xy - filtered_xy                                   (mm)

mapped to cable lengths by the damped least-squares inverse of the x-y rows of the learned
forward model's Jacobian J = d tip / d l (:meth:`MLPForward.jacobian`, at the actual cable
lengths, recomputed every ``jacobian_every_n_ticks``).

A Jacobian the robot's geometry contradicts is not used. Pulling a tendon in bends the tip
towards it at any bend the workspace holds, so the pair Jacobian J_u below is negative
definite in its symmetric part (for constant curvature J_u = -(g I + g' w w^T / theta) / D,
w = -u / D, theta = |w|, g = s (1 - cos theta) / theta^2, g' = dg / dtheta, with g and
g + theta g' > 0 up to theta ~ 2.3 rad). The learned model can break that where its data never
went: under the pulley load at the rectangle's far side (x = -70 mm, 14 mm of cable pulled) one
fit gave d x / d u_1 = +0.3 mm/mm where the drawing says -4.3, the feedback pushed the tip away
and the loop ran 14 mm off its path. Then the constant-curvature J_u of the drawing at the same
lengths is used instead (counted in ``jacobian_fallbacks``; without the drawing's s and D the
last gain is kept, counted in ``jacobian_failures``).

Antagonistic pairs: the correction lives in pair space, u = (u_1, u_2) with
dl = (u_1, u_2, -u_1, -u_2): tendon i + 2 gets the mirror of tendon i's correction, the pair
symmetry of eq. (1) the learning's released targets use too (``learning.released_target``), so
a correction never tightens both tendons of a pair and never moves along the slack direction
the forward model cannot see. The pair Jacobian is J_u = J_xy P, P = [I; -I] (2 x 2), and

    K = J_u^T (J_u J_u^T + lambda^2 I)^-1,    v = K e    (mm of cable per pair)
    u_I <- u_I + gain_per_s * dt * v,          u = u_I + proportional * v,

with u limited in rate (``max_rate_mm_s`` per tendon) and magnitude (``max_correction_mm``).
Anti-windup: the integral does not move towards a limit it is at, nor while the rate limit
holds the output back, and :meth:`limited` takes back a tick's step when the safety filter
clamped, rate-limited or held the command.

Repeating error (iterative learning, ``controller.loop.repeat_memory``): the trajectory repeats
every loop, and an error the plant makes at the same point of every loop (a friction reversal at
a corner, the pulley load's configuration-dependent pull) returns every loop, while feedback
only acts after it has appeared. With :meth:`repeat_every` (the loop calls it with the
trajectory's loop period) and ``step(..., t_s=)`` (trajectory time), a per-phase memory m(t)
is played back as a feed-forward: the output is u = u_I + proportional * v + m(t), under the
same rate and authority limits. Each loop it learns, per phase and ``repeat_lead_s`` earlier,
what the feedback added and what it still missed,

    m_(k+1)(t) = m_k(t) + Q[u_I + repeat_error_gain * v](t + repeat_lead_s)

(Q: the mean over a bin, ``repeat_bins`` per loop, then a three-bin smoothing: the memory
holds the path's slow error, not the loop's own ringing), clipped to ``max_correction_mm``,
adopted at the start of the next loop, where the integral gives up
the part the memory now plays (u_I -= m_(k+1)(0) - m_k(0), the output stays continuous). Moving
the integral into the memory learns the slow part of the repeating error at once; the error
term adds the fast part (after a corner) that the integral reached too late. ``[feedback] repeat
= false`` turns it off.

Tracker loss: when the newest accepted frame is older than the tracker latency plus
``STALE_FRAMES`` frame periods the correction is frozen; after ``freeze_s`` it decays to zero
at ``max_rate_mm_s``, the memory's part included: the loop runs pure feed-forward (and holds,
as always, once the tracker has been lost for ``safety.tracker_lost_s``). The memory learns
nothing while the correction is frozen or decaying.

Per tick nothing is allocated: Python floats for the 2 x 2 algebra, preallocated arrays.
"""

from __future__ import annotations

import math

import numpy as np

from controller.loop.repeat_memory import RepeatMemory
from controller.models.fkm import MLPForward
from controller.rig_config import FeedbackConfig, RigConfig

__all__ = ["STALE_FRAMES", "FeedbackCorrector", "FeedbackError"]

STALE_FRAMES = 2.5  # frame periods without an accepted frame before the correction freezes


class FeedbackError(ValueError):
    """A bad argument to the corrector."""


class FeedbackCorrector:
    """Task-space integral (PI) correction of the feed-forward cable lengths (mm).

    ``fkm``: a fitted forward model (cable lengths (4,) mm -> tip mm in B); ``cfg``: the rig's
    ``[feedback]`` section; ``rate_hz``: ticks per second (one :meth:`step` per tick);
    ``frame_rate_hz``, ``latency_s``: the tracker's frame rate and latency (a frame older than
    the latency plus ``STALE_FRAMES`` periods freezes the correction).
    """

    def __init__(self, fkm: MLPForward, cfg: FeedbackConfig, rate_hz: float,
                 frame_rate_hz: float = 60.0, latency_s: float = 0.0,
                 s_mm: float | None = None, D_mm: float | None = None) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise FeedbackError(f"rate_hz = {rate_hz!r}: must be a positive number")
        if not (math.isfinite(frame_rate_hz) and frame_rate_hz > 0):
            raise FeedbackError(f"frame_rate_hz = {frame_rate_hz!r}: must be a positive number")
        if not callable(getattr(fkm, "jacobian", None)):
            raise FeedbackError(f"the forward model {type(fkm).__name__} has no jacobian()")
        self.fkm = fkm
        self.cfg = cfg
        if (s_mm is None) != (D_mm is None) or (s_mm is not None and not (
                math.isfinite(s_mm) and math.isfinite(D_mm) and 0 < D_mm < s_mm)):
            raise FeedbackError(f"s_mm = {s_mm!r}, D_mm = {D_mm!r}: give both, 0 < D < s")
        self._cc = None if s_mm is None else (float(s_mm), float(D_mm))
        self.dt = 1.0 / float(rate_hz)
        if not (math.isfinite(latency_s) and latency_s >= 0):
            raise FeedbackError(f"latency_s = {latency_s!r}: must be a number >= 0")
        self.stale_after_s = float(latency_s) + STALE_FRAMES / float(frame_rate_hz)
        self.max_step = cfg.max_rate_mm_s * self.dt  # mm per tick per tendon
        self.max_u = cfg.max_correction_mm
        self.lam2 = cfg.damping * cfg.damping
        self.correction_mm = np.zeros(4)  # dl (4,) mm, added to the feed-forward lengths
        self._J = np.empty((3, 4))
        self.counts = dict.fromkeys(
            ("integrating", "frozen", "decaying", "saturated", "rate_limited", "undone",
             "jacobian_updates", "jacobian_failures", "jacobian_fallbacks", "repeat_updates"),
            0)
        self.memory: RepeatMemory | None = None
        self._m = [0.0, 0.0]  # the memory's value played this tick, per pair (mm)
        self.reset()

    def repeat_every(self, period_s: float) -> None:
        """The trajectory repeats every ``period_s`` (s): learn its repeating error (a new,
        empty memory; none when ``[feedback] repeat`` is false)."""
        cfg = self.cfg
        if not cfg.repeat:
            self.memory = None
            return
        try:
            self.memory = RepeatMemory(period_s, cfg.repeat_bins,
                                       min(cfg.repeat_lead_s, period_s / 2),
                                       cfg.repeat_smooth, self.max_u)
        except ValueError as exc:
            raise FeedbackError(f"repeat_every({period_s!r}): {exc}") from None

    @classmethod
    def from_rig(cls, rig: RigConfig, fkm: MLPForward) -> FeedbackCorrector:
        """A corrector with the rig's ``[feedback]`` section, loop rate and tracker rate."""
        return cls(fkm, rig.feedback, rig.loop.rate_hz, rig.tracker.frame_rate_hz,
                   rig.tracker.latency_s, rig.robot.length_mm, rig.robot.tendon_radius_mm)

    def reset(self) -> None:
        """Zero correction, integral and Jacobian (e.g. at the start of a run)."""
        self.correction_mm[:] = 0.0
        self._u = [0.0, 0.0]  # output, per pair (mm)
        self._ui = [0.0, 0.0]  # integral state, per pair (mm)
        self._last_dui = [0.0, 0.0]
        self._last_du = [0.0, 0.0]
        self._K = (0.0, 0.0, 0.0, 0.0)  # row-major 2 x 2: v = K e
        self._have_K = False
        self._ticks = 0
        self._m[0] = self._m[1] = 0.0
        if self.memory is not None:
            self.memory.reset()

    @property
    def pair_mm(self) -> tuple[float, float]:
        """The correction of tendons 1 and 2 (mm); tendons 3 and 4 get the negatives."""
        return self._u[0], self._u[1]

    # ------------------------------------------------------------------ per tick

    def step(self, desired_xy: np.ndarray, tip_xy: np.ndarray, frame_age_s: float,
             lengths_mm: np.ndarray, t_s: float = math.nan) -> np.ndarray:
        """One tick: the correction (4,) mm for this tick's command (also ``correction_mm``).

        ``desired_xy``, ``tip_xy``: desired and filtered tip in B (mm; the first two entries
        are used); ``frame_age_s``: time since the last accepted tracker frame (s, inf when
        none); ``lengths_mm`` (4,): the actual cable lengths, where the Jacobian is taken;
        ``t_s``: trajectory time (s, NaN: none, e.g. the approach), where the repeating-error
        memory plays and learns (after :meth:`repeat_every`).
        """
        self._last_dui[0] = self._last_dui[1] = 0.0
        self._last_du[0] = self._last_du[1] = 0.0
        if not frame_age_s <= self.cfg.freeze_s:  # also NaN
            return self._decay()
        if frame_age_s > self.stale_after_s:
            self.counts["frozen"] += 1
            if self.memory is not None:
                self.memory.pause()
            return self.correction_mm
        if self._ticks % self.cfg.jacobian_every_n_ticks == 0 or not self._have_K:
            self._update_gain(lengths_mm)
        self._ticks += 1
        ex = desired_xy.item(0) - tip_xy.item(0)  # item(): Python floats, no numpy scalars
        ey = desired_xy.item(1) - tip_xy.item(1)
        if not (self._have_K and math.isfinite(ex) and math.isfinite(ey)):
            self.counts["frozen"] += 1
            return self.correction_mm
        k0, k1, k2, k3 = self._K
        v = (k0 * ex + k1 * ey, k2 * ex + k3 * ey)
        mem = self.memory
        repeat = mem is not None and math.isfinite(t_s)
        if repeat:
            adopted = mem.advance(t_s)
            for j in (0, 1):
                m = mem.value(t_s, j)
                if adopted:  # the memory now plays what the integral held: hand it over
                    self._ui[j] -= m - self._m[j]
                self._m[j] = m
        else:
            self._m[0] = self._m[1] = 0.0
        cfg = self.cfg
        gdt = cfg.gain_per_s * self.dt
        lim = self.max_u
        saturated = rate_limited = False
        for j in (0, 1):
            u, ui = self._u[j], self._ui[j]
            dui = gdt * v[j]
            if (u >= lim and dui > 0.0) or (u <= -lim and dui < 0.0):
                dui = 0.0  # at the authority limit: do not wind up
                saturated = True
            ui_new = min(max(ui + dui, -lim), lim)
            target = ui_new + cfg.proportional * v[j] + self._m[j]
            du = target - u
            if du > self.max_step or du < -self.max_step:
                du = self.max_step if du > 0.0 else -self.max_step
                rate_limited = True
                if (du > 0.0) == (dui > 0.0):
                    ui_new = ui  # the rate limit holds the output back: keep the integral
            u_new = min(max(u + du, -lim), lim)
            if abs(u_new) >= lim:
                saturated = True
            self._last_dui[j] = ui_new - ui
            self._last_du[j] = u_new - u
            self._ui[j] = ui_new
            self._u[j] = u_new
        if repeat:
            n = mem.updates
            ge = cfg.repeat_error_gain
            mem.learn(t_s, self._ui[0] + ge * v[0], self._ui[1] + ge * v[1])
            self.counts["repeat_updates"] += mem.updates - n
        self.counts["integrating"] += 1
        self.counts["saturated"] += saturated
        self.counts["rate_limited"] += rate_limited
        return self._publish()

    def limited(self) -> None:
        """The safety filter clamped, rate-limited or held this tick's command: take back this
        tick's step of the integral and the output (anti-windup)."""
        if self._last_du[0] or self._last_du[1] or self._last_dui[0] or self._last_dui[1]:
            for j in (0, 1):
                self._ui[j] -= self._last_dui[j]
                self._u[j] -= self._last_du[j]
                self._last_dui[j] = self._last_du[j] = 0.0
            self.counts["undone"] += 1
            self._publish()

    def release(self) -> np.ndarray:
        """A tick without feedback (e.g. learning mode with ``in_learning = false``): the
        correction decays to zero at the rate limit."""
        self._last_dui[0] = self._last_dui[1] = 0.0
        self._last_du[0] = self._last_du[1] = 0.0
        return self._decay()

    # ------------------------------------------------------------------ parts

    def _decay(self) -> np.ndarray:
        if self.memory is not None:
            self.memory.pause()
        if self._u[0] == 0.0 and self._u[1] == 0.0:
            self._ui[0] = self._ui[1] = 0.0
            self._m[0] = self._m[1] = 0.0
            return self.correction_mm
        step = self.max_step
        for j in (0, 1):
            u = self._u[j]
            u = 0.0 if abs(u) <= step else u - step if u > 0.0 else u + step
            self._u[j] = u
            self._ui[j] = u - self._m[j]  # the integral part: the memory's is added back
        self.counts["decaying"] += 1
        return self._publish()

    def _publish(self) -> np.ndarray:
        c = self.correction_mm
        c[0], c[1] = self._u[0], self._u[1]
        c[2], c[3] = -self._u[0], -self._u[1]
        return c

    def _cc_pair_jacobian(self, lengths_mm: np.ndarray) -> tuple[float, float, float, float]:
        """The constant-curvature pair Jacobian (a, b, c, d) = d (x, y) / d (u_1, u_2), mm/mm,
        of the drawing's s and D at ``lengths_mm`` (module docstring)."""
        s, D = self._cc  # type: ignore[misc]
        w1 = -(lengths_mm.item(0) - lengths_mm.item(2)) / (2.0 * D)
        w2 = -(lengths_mm.item(1) - lengths_mm.item(3)) / (2.0 * D)
        th = math.hypot(w1, w2)
        if th < 1e-6:
            g, h = s / 2.0, 0.0
        else:
            g = s * (1.0 - math.cos(th)) / (th * th)
            # g' w w^T / theta, with g' = s (theta sin theta - 2 (1 - cos theta)) / theta^3
            h = s * (th * math.sin(th) - 2.0 * (1.0 - math.cos(th))) / (th ** 4)
        return (-(g + h * w1 * w1) / D, -h * w1 * w2 / D, -h * w1 * w2 / D,
                -(g + h * w2 * w2) / D)

    def _update_gain(self, lengths_mm: np.ndarray) -> None:
        """K = J_u^T (J_u J_u^T + lambda^2 I)^-1 at ``lengths_mm``; kept when J fails."""
        try:
            J = self.fkm.jacobian(lengths_mm, out=self._J)
        except ValueError:
            self.counts["jacobian_failures"] += 1
            return
        # J_u = J_xy P with P = [I; -I]: column j is d xy / d l_j - d xy / d l_(j+2)
        a = J.item(0, 0) - J.item(0, 2)
        b = J.item(0, 1) - J.item(0, 3)
        c = J.item(1, 0) - J.item(1, 2)
        d = J.item(1, 1) - J.item(1, 3)
        if not (a < 0.0 and d < 0.0 and 4.0 * a * d > (b + c) * (b + c)):
            if self._cc is None:  # no drawing to fall back on: keep the last gain
                self.counts["jacobian_failures"] += 1
                return
            a, b, c, d = self._cc_pair_jacobian(lengths_mm)
            self.counts["jacobian_fallbacks"] += 1
        m00 = a * a + b * b + self.lam2
        m01 = a * c + b * d
        m11 = c * c + d * d + self.lam2
        det = m00 * m11 - m01 * m01
        if not (math.isfinite(det) and det > 1e-12):
            self.counts["jacobian_failures"] += 1
            return
        i00, i01, i11 = m11 / det, -m01 / det, m00 / det
        # K = J_u^T M^-1, J_u = [[a, b], [c, d]]
        self._K = (a * i00 + c * i01, a * i01 + c * i11,
                   b * i00 + d * i01, b * i01 + d * i11)
        self._have_K = True
        self.counts["jacobian_updates"] += 1
