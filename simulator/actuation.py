"""Four tendon actuators: Maxon motor + linear module (lead screw) + EPOS4 position loop.

Model per axis (docs/actuation_tracker.md):

* Position loop: first order of closed-loop bandwidth f (time constant tau = 1 / (2 pi f)),
  acting on the encoder reading: over a step dt the module moves
  (target - measured) (1 - exp(-dt / tau)), exact for any dt while no limit is active.
* Velocity limit: that move is clipped to +-v_max dt, v_max the smaller of the motor limit
  (ActuationParams.max_velocity_mm_s) and the drive's (DrivesConfig.max_velocity_mm_s).
* Force limit: the module pulls (moves +) against the tendon tension. While the tension is at or
  above max_force_n it cannot pull any further: it stalls (no + motion) with the current
  saturated; releasing (- motion) is always possible. No inertia (the tendon load dominates).
* Current: no_load_current_a + tension / force_per_amp_n, saturated at
  no_load_current_a + max_force_n / force_per_amp_n (reached exactly when stalled).
* Following error: target - true position (mm); ``following_error_exceeded`` flags the axes
  beyond the drive's window (the drive emulator turns it into EMCY 0x8611).
* Encoder: counts = round(true position * counts_per_mm).

``step`` allocates nothing: every intermediate lives in a preallocated buffer. The arrays the
properties return are read-only views of the internal state, updated in place by ``step``.
Units: mm, mm/s, N, A, s; + = tendon pulled in.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from controller.rig_config import ActuationParams, DrivesConfig

__all__ = ["N_AXES", "ActuationError", "TendonActuators"]

N_AXES = 4


# rows of the float state and entries of the constants handed to the kernel
POS, TARGET, MEAS, VEL, CUR, FE = range(6)
TAU, VMAX, FMAX, KF, I0, IMAX, CPM, FE_WINDOW = range(8)


@njit(cache=True)
def _step_axes(dt: float, k: np.ndarray, force: np.ndarray, x: np.ndarray,
               fe_over: np.ndarray, stalled: np.ndarray, counts: np.ndarray) -> None:
    """One step of the four axes in place: x (6, 4) state rows, k the constants above."""
    gain = -math.expm1(-dt / k[TAU])
    vstep = k[VMAX] * dt
    for i in range(x.shape[1]):
        # loop error on the encoder reading, first-order response, velocity clip
        move = min(max((x[TARGET, i] - x[MEAS, i]) * gain, -vstep), vstep)
        # stall: no pulling in while the tension is at the force limit
        stalled[i] = move > 0.0 and force[i] >= k[FMAX]
        if stalled[i]:
            move = 0.0
        x[POS, i] += move
        x[VEL, i] = move / dt
        x[CUR, i] = min(max(force[i], 0.0) / k[KF] + k[I0], k[IMAX])
        c = np.rint(x[POS, i] * k[CPM])
        counts[i] = np.int64(c)
        x[MEAS, i] = c / k[CPM]
        x[FE, i] = x[TARGET, i] - x[POS, i]
        fe_over[i] = abs(x[FE, i]) > k[FE_WINDOW]


class ActuationError(ValueError):
    """A bad argument to the actuator model (shape, value)."""


def _ro(a: np.ndarray) -> np.ndarray:
    v = a.view()
    v.flags.writeable = False
    return v


class TendonActuators:
    """Four position-controlled linear modules, vectorised over the axes."""

    def __init__(self, drives: DrivesConfig, params: ActuationParams) -> None:
        self.counts_per_mm = float(drives.counts_per_mm)
        self.tau_s = 1.0 / (2.0 * math.pi * params.bandwidth_hz)
        self.max_velocity_mm_s = min(params.max_velocity_mm_s, drives.max_velocity_mm_s)
        self.max_force_n = float(params.max_force_n)
        self.force_per_amp_n = float(params.force_per_amp_n)
        self.no_load_current_a = float(params.no_load_current_a)
        self.max_current_a = self.no_load_current_a + self.max_force_n / self.force_per_amp_n
        self.following_error_window_mm = float(drives.following_error_window_mm)

        z = np.zeros(N_AXES)
        self._x = np.zeros((6, N_AXES))
        self._pos, self._target, self._meas, self._vel, self._cur, self._fe = self._x
        self._consts = np.array([self.tau_s, self.max_velocity_mm_s, self.max_force_n,
                                 self.force_per_amp_n, self.no_load_current_a,
                                 self.max_current_a, self.counts_per_mm,
                                 self.following_error_window_mm])
        self._tmp = z.copy()
        # scalars as 0-d arrays: a Python float passed to a ufunc costs an array each call
        k0 = {"cpm": self.counts_per_mm, "1/cpm": 1.0 / self.counts_per_mm,
              "fe_window": self.following_error_window_mm}
        self._k = {name: np.array(v) for name, v in k0.items()}
        self._counts = np.zeros(N_AXES, dtype=np.int64)
        self._stalled = np.zeros(N_AXES, dtype=bool)
        self._fe_over = np.zeros(N_AXES, dtype=bool)
        self._views = {k: _ro(getattr(self, k)) for k in
                       ("_pos", "_target", "_vel", "_cur", "_fe", "_stalled", "_fe_over",
                        "_counts")}
        self.reset(z)

    # ----------------------------------------------------------------------------- commands

    def reset(self, positions_mm: np.ndarray) -> None:
        """Put the modules at ``positions_mm`` (4,), at rest, with the targets there."""
        p = self._vec("positions_mm", positions_mm)
        self._pos[:] = p
        self._target[:] = p
        self._vel[:] = 0.0
        self._stalled[:] = False
        self._cur[:] = self.no_load_current_a
        self._update_outputs()

    def set_targets_mm(self, targets_mm: np.ndarray) -> None:
        """New position targets (4,) in mm, + = pulled in."""
        self._target[:] = self._vec("targets_mm", targets_mm)
        self._update_following_error()

    def set_targets_counts(self, counts: np.ndarray) -> None:
        """New position targets (4,) in encoder counts (integers)."""
        c = np.asarray(counts)
        if c.shape != (N_AXES,) or not np.issubdtype(c.dtype, np.integer):
            raise ActuationError(f"counts must be an integer array of shape (4,), got "
                                 f"{c.dtype} {c.shape}")
        self.set_targets_mm(c / self.counts_per_mm)

    def step(self, dt_s: float, tendon_force_n: np.ndarray) -> None:
        """Advance by ``dt_s`` (s) against the tendon tensions (4,) in N. Allocates nothing."""
        if not dt_s > 0.0:
            raise ActuationError(f"dt_s = {dt_s!r}: must be > 0")
        f = tendon_force_n
        if not isinstance(f, np.ndarray) or f.shape != (N_AXES,) or f.dtype != np.float64:
            raise ActuationError("tendon_force_n must be a float64 numpy array of shape (4,)")
        _step_axes(dt_s, self._consts, f, self._x, self._fe_over, self._stalled, self._counts)

    def _update_outputs(self) -> None:
        k = self._k
        np.multiply(self._pos, k["cpm"], out=self._meas)
        np.rint(self._meas, out=self._meas)
        np.copyto(self._counts, self._meas, casting="unsafe")  # whole numbers, exact in int64
        np.multiply(self._meas, k["1/cpm"], out=self._meas)
        self._update_following_error()

    def _update_following_error(self) -> None:
        np.subtract(self._target, self._pos, out=self._fe)
        np.abs(self._fe, out=self._tmp)
        np.greater(self._tmp, self._k["fe_window"], out=self._fe_over)

    def _vec(self, name: str, value: np.ndarray) -> np.ndarray:
        v = np.asarray(value, dtype=float)
        if v.shape != (N_AXES,):
            raise ActuationError(f"{name} must have shape (4,), got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ActuationError(f"{name} must be finite, got {v.tolist()}")
        return v

    # ------------------------------------------------------------------------------ outputs

    def encoder_counts(self) -> np.ndarray:
        """(4,) int64 encoder counts of the true positions (read-only view, updated by step)."""
        return self._views["_counts"]

    @property
    def positions_mm(self) -> np.ndarray:
        """(4,) true module positions (mm, read-only view)."""
        return self._views["_pos"]

    @property
    def targets_mm(self) -> np.ndarray:
        """(4,) current targets (mm, read-only view)."""
        return self._views["_target"]

    @property
    def velocities_mm_s(self) -> np.ndarray:
        """(4,) module velocities over the last step (mm/s, read-only view)."""
        return self._views["_vel"]

    @property
    def currents_a(self) -> np.ndarray:
        """(4,) motor currents (A, read-only view)."""
        return self._views["_cur"]

    @property
    def following_error_mm(self) -> np.ndarray:
        """(4,) target - true position (mm, read-only view)."""
        return self._views["_fe"]

    @property
    def following_error_exceeded(self) -> np.ndarray:
        """(4,) bool: |following error| beyond the drive's window (read-only view)."""
        return self._views["_fe_over"]

    @property
    def stalled(self) -> np.ndarray:
        """(4,) bool: the axis wanted to pull in but was held at the force limit (last step)."""
        return self._views["_stalled"]
