"""FTRL-Proximal per coordinate over a flat weight vector (McMahan et al. 2013).

The update is TensorFlow's ``ApplyFtrl`` kernel (``ApplyFtrlV2`` with ``l2_shrinkage = 0``, where
its two variants coincide), tensorflow/core/kernels/training_ops.cc, ``struct ApplyFtrl<CPUDevice,
T>``; per coordinate, with accumulator ``n`` and linear term ``z``::

    n_new = n + g^2
    z    += g - (n_new^(-p) - n^(-p)) / alpha * w          p = lr_power (-0.5: a square root)
    q     = n_new^(-p) / alpha + 2 * l2_eff
    w     = (sign(z) * l1 - z) / q   if |z| > l1   else 0
    n     = n_new

``beta`` (the paper's per-coordinate rate alpha / (beta + sqrt(n))) enters as Keras' Ftrl does it
(keras/src/optimizers/ftrl.py, ``update_step``): ``l2_eff = l2 + beta / (2 alpha)``, so that
``q = (beta + sqrt(n)) / alpha + 2 l2``. ``n`` starts at ``initial_accumulator_value`` as in TF.

Two departures, both needed to learn online from a pretrained network:

* **Warm start.** TF starts ``z`` at 0, which puts every weight at 0 on the first step (applied to
  a pretrained CCMINN it kept 0.5 % of the weight norm). Here ``z`` is set from the current
  weights so that the closed form above returns them: ``z = -w q - sign(w) l1``. A zero gradient
  then leaves the weights unchanged, and with ``l1 = 0`` every step is ``w -= g / q_new``, an
  AdaGrad step from the current weights. The L2 terms then shrink the step, they no longer pull
  the weights towards 0.
* **Accumulator cap.** ``n`` only grows, so the steps shrink like 1/sqrt(t) and learning freezes
  on a plant that keeps drifting. ``max_accum`` caps ``n`` per coordinate (the cap is applied to
  ``n_new`` before it enters ``z`` and ``q``, so ``z`` and ``w`` stay consistent and a capped
  coordinate steps at the constant rate alpha / (beta + max_accum^(-p))); :meth:`FtrlProximal.reset`
  restarts ``n`` from its initial value. With ``max_accum = inf`` the update is TF's exactly.

State is float64 (the weights handed out are float32 for the model's flat buffer).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["DEFAULT_INITIAL_ACCUM", "DEFAULT_MAX_ACCUM", "FtrlParams", "FtrlProximal"]

#: TF's default ``initial_accumulator_value``
DEFAULT_INITIAL_ACCUM = 0.1
#: accumulator cap; rig field wanted: learning.ftrl_max_accum. On the synthetic drifting plant
#: of benchmarks/learner.py (CCMINN, MAPE %, alpha 1e-3, 200 steps per pool) the busiest
#: coordinates reach 1e6 after ~20 pools and 5e6 after 100; a cap of 1e6 bounds the step decay
#: there at no cost in final loss, 1e5 or less leaves a visibly higher noise floor.
DEFAULT_MAX_ACCUM = 1.0e6


@dataclass(frozen=True)
class FtrlParams:
    """FTRL hyper-parameters (dimensionless, in the units of the loss and the weights)."""

    alpha: float = 0.05
    beta: float = 1.0
    l1: float = 0.0
    l2: float = 0.0
    lr_power: float = -0.5
    initial_accumulator_value: float = DEFAULT_INITIAL_ACCUM
    max_accum: float = DEFAULT_MAX_ACCUM

    def __post_init__(self) -> None:
        checks = [
            ("alpha", self.alpha > 0 and math.isfinite(self.alpha), "must be > 0"),
            ("beta", self.beta >= 0 and math.isfinite(self.beta), "must be >= 0"),
            ("l1", self.l1 >= 0 and math.isfinite(self.l1), "must be >= 0"),
            ("l2", self.l2 >= 0 and math.isfinite(self.l2), "must be >= 0"),
            ("lr_power", self.lr_power <= 0 and math.isfinite(self.lr_power), "must be <= 0"),
            ("initial_accumulator_value", self.initial_accumulator_value >= 0
             and math.isfinite(self.initial_accumulator_value), "must be >= 0"),
            ("max_accum", self.max_accum >= self.initial_accumulator_value
             and self.max_accum > 0, "must be > 0 and >= initial_accumulator_value"),
        ]
        for name, ok, why in checks:
            if not ok:
                raise ValueError(f"FTRL {name} = {getattr(self, name)!r} {why}")
        if self.initial_accumulator_value == 0 and self.beta == 0 and self.l2 == 0:
            raise ValueError("FTRL needs initial_accumulator_value > 0, beta > 0 or l2 > 0: "
                             "otherwise the first step divides by zero")

    @classmethod
    def from_config(cls, learning: object, **overrides: float) -> FtrlParams:
        """From a ``LearningConfig`` (its ftrl_* values), plus overrides."""
        kw: dict[str, float] = {
            "alpha": float(learning.ftrl_alpha),  # type: ignore[attr-defined]
            "beta": float(learning.ftrl_beta),  # type: ignore[attr-defined]
            "l1": float(learning.ftrl_l1),  # type: ignore[attr-defined]
            "l2": float(learning.ftrl_l2),  # type: ignore[attr-defined]
            "max_accum": float(learning.ftrl_max_accum),  # type: ignore[attr-defined]
            "initial_accumulator_value": float(learning.ftrl_initial_accum),  # type: ignore
        }
        kw.update(overrides)
        return cls(**kw)

    @property
    def l2_eff(self) -> float:
        """TF kernel's l2 with Keras' beta folded in: l2 + beta / (2 alpha)."""
        return self.l2 + self.beta / (2.0 * self.alpha)


class FtrlProximal:
    """FTRL-Proximal state over one flat weight vector, warm-started from ``weights``.

    ``step(grad)`` applies one update and returns the new weights (float32 view, valid until the
    next step). ``warm_start(w)`` re-derives ``z`` from weights set from outside (e.g. after a
    rejected candidate); ``reset()`` also restarts the accumulator.
    """

    def __init__(self, weights: np.ndarray, params: FtrlParams = FtrlParams()) -> None:
        w = np.asarray(weights)
        if w.ndim != 1 or w.shape[0] == 0:
            raise ValueError(f"FTRL needs a non-empty 1-D weight vector, got shape {w.shape}")
        self.params = params
        self.n = int(w.shape[0])
        self._p = -float(params.lr_power)  # exponent applied to the accumulator
        self._w = np.empty(self.n, dtype=np.float64)
        self._w32 = np.empty(self.n, dtype=np.float32)
        self.accum = np.full(self.n, params.initial_accumulator_value, dtype=np.float64)
        self.linear = np.zeros(self.n, dtype=np.float64)
        self.steps = 0
        self.warm_start(w)

    @classmethod
    def from_state(cls, weights: np.ndarray, accum: np.ndarray, linear: np.ndarray,
                   params: FtrlParams = FtrlParams()) -> FtrlProximal:
        """An optimiser with given TF-style state (var, accum, linear); for checks against TF."""
        opt = cls(weights, params)
        a = np.asarray(accum, dtype=np.float64)
        z = np.asarray(linear, dtype=np.float64)
        if a.shape != (opt.n,) or z.shape != (opt.n,):
            raise ValueError(f"accum {a.shape} and linear {z.shape} must have shape ({opt.n},)")
        if np.any(a < 0) or not np.all(np.isfinite(a)):
            raise ValueError("accum must be finite and >= 0")
        opt.accum[:] = a
        opt.linear[:] = z
        opt._w[:] = np.asarray(weights, dtype=np.float64)
        return opt

    # ------------------------------------------------------------------ state
    @property
    def weights(self) -> np.ndarray:
        """Current weights, float32 (a copy)."""
        return self._w.astype(np.float32)

    def _pow(self, a: np.ndarray) -> np.ndarray:
        return np.sqrt(a) if self._p == 0.5 else np.power(a, self._p)

    def _quadratic(self, accum: np.ndarray) -> np.ndarray:
        return self._pow(accum) / self.params.alpha + 2.0 * self.params.l2_eff

    def warm_start(self, weights: np.ndarray) -> None:
        """Set the weights and derive ``z`` so that the FTRL closed form returns them."""
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (self.n,):
            raise ValueError(f"weights have shape {w.shape}, the optimiser holds ({self.n},)")
        if not np.all(np.isfinite(w)):
            raise ValueError("cannot warm-start FTRL from NaN or infinite weights")
        l1 = self.params.l1
        # weights with |w| that small would need |z| <= l1 and become exactly 0: that is what
        # FTRL with l1 > 0 does anyway
        self.linear[:] = -w * self._quadratic(self.accum) - np.sign(w) * l1
        self._w[:] = w

    def reset(self, weights: np.ndarray | None = None) -> None:
        """Restart the accumulator at its initial value and warm-start from ``weights``
        (default: the current ones). Use it when the plant has changed and steps should grow."""
        w = self._w.copy() if weights is None else weights
        self.accum[:] = self.params.initial_accumulator_value
        self.warm_start(w)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The live float64 (weights, accumulator, linear) arrays, for a compiled loop that
        applies :meth:`step` itself (``controller.learning.ccminn_fit``); it must add its steps to
        ``steps``."""
        return self._w, self.accum, self.linear

    def saturated_fraction(self) -> float:
        """Share of coordinates whose accumulator sits at ``max_accum``."""
        return float(np.mean(self.accum >= self.params.max_accum))

    # ------------------------------------------------------------------ update
    def step(self, grad: np.ndarray) -> np.ndarray:
        """One FTRL-Proximal update with gradient ``grad`` (n,); returns the new weights
        (float32, owned by the optimiser: copy it if you keep it past the next step)."""
        g = np.asarray(grad, dtype=np.float64)
        if g.shape != (self.n,):
            raise ValueError(f"gradient has shape {g.shape}, expected ({self.n},)")
        prm = self.params
        new_accum = self.accum + g * g
        if prm.max_accum < math.inf:
            np.minimum(new_accum, prm.max_accum, out=new_accum)
        sigma = (self._pow(new_accum) - self._pow(self.accum)) / prm.alpha
        self.linear += g - sigma * self._w
        q = self._quadratic(new_accum)
        z = self.linear
        if prm.l1 > 0:
            w = (np.sign(z) * prm.l1 - z) / q
            w[np.abs(z) <= prm.l1] = 0.0
        else:
            w = -z / q
        self._w[:] = w
        self.accum[:] = new_accum
        self.steps += 1
        self._w32[:] = self._w
        return self._w32
