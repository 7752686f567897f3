"""Forward kinematic models: tendon displacements -> tip position (Melingui et al.).

Three models share one interface, ``predict(lengths_mm (N, 4)) -> tip_mm (N, 3)`` in frame B:

* :class:`CCForward`: the constant-curvature geometric model (``controller.kinematics``), no
  fitting: the baseline.
* :class:`MLPForward`: a multilayer perceptron with two tanh hidden layers (Adam on MSE).
* :class:`RBFForward`: a Gaussian radial basis function network, eqs. (1)-(2) of the paper: P
  centres c_j (k-means on the training inputs), one width sigma, output weights by linear least
  squares (plus a bias).

The learned models see the four tendon displacements delta_i = l_i - s (mm), standardised with
the training set's mean and spread, and predict the standardised tip. :func:`grid_search_rbf`
and :func:`grid_search_mlp` pick the number of centres / width and the hidden width on a
validation split, as the paper does.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from scipy.cluster.vq import kmeans2

from controller.kinematics import tip_from_cable_lengths

__all__ = [
    "CCForward",
    "GridResult",
    "MLPForward",
    "RBFForward",
    "grid_search_mlp",
    "grid_search_rbf",
    "mean_errors",
]


def _check_xy(lengths: np.ndarray, tips: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    L = np.asarray(lengths, dtype=float)
    if L.ndim != 2 or L.shape[1] != 4:
        raise ValueError(f"lengths must have shape (N, 4) in mm, got {L.shape}")
    if tips is None:
        return (L,)
    T = np.asarray(tips, dtype=float)
    if T.shape != (L.shape[0], 3):
        raise ValueError(f"tips must have shape ({L.shape[0]}, 3) in mm, got {T.shape}")
    return L, T


def mean_errors(pred: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """Mean absolute error per axis and mean Euclidean error (mm), as the paper's Table 2."""
    d = np.asarray(pred, float) - np.asarray(true, float)
    return {"x": float(np.mean(np.abs(d[:, 0]))), "y": float(np.mean(np.abs(d[:, 1]))),
            "z": float(np.mean(np.abs(d[:, 2]))),
            "euclid": float(np.mean(np.linalg.norm(d, axis=1)))}


class CCForward:
    """Constant-curvature forward kinematics for backbone length s and tendon radius D (mm)."""

    def __init__(self, s_mm: float, D_mm: float) -> None:
        self.s = float(s_mm)
        self.D = float(D_mm)

    def predict(self, lengths_mm: np.ndarray) -> np.ndarray:
        """Tips (N, 3) in mm for cable lengths (N, 4) in mm."""
        (L,) = _check_xy(lengths_mm)
        return tip_from_cable_lengths(L, self.s, self.D)


class _Scaler:
    """Standardisation fitted on the training data (zero mean, unit spread per column)."""

    def __init__(self, data: np.ndarray) -> None:
        self.mean = data.mean(axis=0)
        self.std = np.maximum(data.std(axis=0), 1e-9)

    @classmethod
    def of(cls, mean: np.ndarray, std: np.ndarray) -> _Scaler:
        """A scaler with given mean and spread (e.g. read from a file)."""
        sc = cls.__new__(cls)
        sc.mean = np.array(mean, dtype=float)
        sc.std = np.array(std, dtype=float)
        return sc

    def __call__(self, data: np.ndarray) -> np.ndarray:
        return (data - self.mean) / self.std

    def inverse(self, data: np.ndarray) -> np.ndarray:
        return data * self.std + self.mean


class RBFForward:
    """Gaussian RBF network with ``n_centres`` centres and width ``sigma`` (standardised units)."""

    def __init__(self, s_mm: float, n_centres: int = 40, sigma: float = 0.5, seed: int = 0,
                 ridge: float = 1e-8) -> None:
        if n_centres < 1 or sigma <= 0:
            raise ValueError(f"RBF needs n_centres >= 1 and sigma > 0, got {n_centres}, {sigma}")
        self.s = float(s_mm)
        self.n_centres = int(n_centres)
        self.sigma = float(sigma)
        self.seed = int(seed)
        self.ridge = float(ridge)
        self.centres: np.ndarray | None = None
        self.weights: np.ndarray | None = None

    def _phi(self, z: np.ndarray) -> np.ndarray:
        assert self.centres is not None
        d2 = ((z[:, None, :] - self.centres[None, :, :]) ** 2).sum(axis=2)
        phi = np.exp(-0.5 * d2 / (self.sigma * self.sigma))
        return np.hstack([phi, np.ones((z.shape[0], 1))])

    def fit(self, lengths_mm: np.ndarray, tips_mm: np.ndarray) -> RBFForward:
        """Centres by k-means, then output weights by regularised least squares."""
        L, T = _check_xy(lengths_mm, tips_mm)
        if L.shape[0] < self.n_centres:
            raise ValueError(f"{L.shape[0]} samples cannot place {self.n_centres} centres")
        self.x_scale = _Scaler(L - self.s)
        self.y_scale = _Scaler(T)
        z = self.x_scale(L - self.s)
        rng = np.random.default_rng(self.seed)
        init = z[rng.choice(z.shape[0], self.n_centres, replace=False)]
        self.centres, _ = kmeans2(z, init, iter=30, minit="matrix", seed=self.seed)
        phi = self._phi(z)
        A = phi.T @ phi + self.ridge * np.eye(phi.shape[1])
        self.weights = np.linalg.solve(A, phi.T @ self.y_scale(T))
        return self

    def predict(self, lengths_mm: np.ndarray) -> np.ndarray:
        """Tips (N, 3) in mm for cable lengths (N, 4) in mm."""
        if self.weights is None:
            raise RuntimeError("RBFForward.predict before fit")
        (L,) = _check_xy(lengths_mm)
        return self.y_scale.inverse(self._phi(self.x_scale(L - self.s)) @ self.weights)


class MLPForward:
    """MLP 4 -> hidden -> hidden -> 3 with tanh, trained with Adam on MSE (standardised units)."""

    def __init__(self, s_mm: float, hidden: int = 32, epochs: int = 300, lr: float = 3e-3,
                 batch_size: int = 64, seed: int = 0) -> None:
        if hidden < 1 or epochs < 0:
            raise ValueError(f"MLP needs hidden >= 1 and epochs >= 0, got {hidden}, {epochs}")
        self.s = float(s_mm)
        self.hidden = int(hidden)
        self.epochs = int(epochs)
        self.lr = float(lr)
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        torch.manual_seed(self.seed)
        h = self.hidden
        self.net = torch.nn.Sequential(torch.nn.Linear(4, h), torch.nn.Tanh(),
                                       torch.nn.Linear(h, h), torch.nn.Tanh(),
                                       torch.nn.Linear(h, 3))
        self._fitted = False
        self._jac: _MLPJacobian | None = None

    def fit(self, lengths_mm: np.ndarray, tips_mm: np.ndarray) -> MLPForward:
        """Adam with a cosine-decayed learning rate over ``epochs`` epochs."""
        L, T = _check_xy(lengths_mm, tips_mm)
        self.x_scale = _Scaler(L - self.s)
        self.y_scale = _Scaler(T)
        x = torch.as_tensor(self.x_scale(L - self.s), dtype=torch.float32)
        y = torch.as_tensor(self.y_scale(T), dtype=torch.float32)
        gen = torch.Generator().manual_seed(self.seed)
        opt = torch.optim.Adam(self.net.parameters(), lr=self.lr, foreach=False)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(self.epochs, 1),
                                                           eta_min=self.lr * 0.01)
        for _ in range(self.epochs):
            order = torch.randperm(x.shape[0], generator=gen)
            for i in range(0, x.shape[0], self.batch_size):
                idx = order[i:i + self.batch_size]
                opt.zero_grad()
                loss = torch.mean((self.net(x[idx]) - y[idx]) ** 2)
                loss.backward()
                opt.step()
            sched.step()
        self._fitted = True
        self._jac = None
        return self

    def predict(self, lengths_mm: np.ndarray) -> np.ndarray:
        """Tips (N, 3) in mm for cable lengths (N, 4) in mm."""
        if not self._fitted:
            raise RuntimeError("MLPForward.predict before fit")
        (L,) = _check_xy(lengths_mm)
        with torch.no_grad():
            out = self.net(torch.as_tensor(self.x_scale(L - self.s), dtype=torch.float32))
        return self.y_scale.inverse(out.numpy().astype(float))

    def jacobian(self, lengths_mm: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """d tip / d cable length (3, 4) in mm per mm at cable lengths (4,) mm (tip in frame B).

        Analytic, through both scalers, in float64 numpy. With ``out`` (3, 4) given, nothing
        is allocated (buffers are kept per model; one caller thread). Call :meth:`refresh`
        after changing the network's weights by hand (``fit`` and loading do it).
        """
        if not self._fitted:
            raise RuntimeError("MLPForward.jacobian before fit")
        if self._jac is None:
            self._jac = _MLPJacobian(self)
        return self._jac(lengths_mm, out)

    def refresh(self) -> None:
        """Forget the Jacobian's copy of the weights (after they were changed)."""
        self._jac = None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_jac"] = None  # buffers and views: rebuilt on the next jacobian()
        return state


class _MLPJacobian:
    """The Jacobian of a fitted :class:`MLPForward`, with float64 copies of its weights.

    tip = diag(sy) W3 tanh(W2 tanh(W1 z + b1) + b2) + b3 (+ mean), z = (l - s - mx) / sx, so
    column c of J is diag(sy) W3 diag(1 - h2^2) W2 diag(1 - h1^2) W1[:, c] / sx[c]. Computed
    column by column with 1-D operations into preallocated buffers: a broadcasting ufunc
    would allocate its iterator on every call.
    """

    def __init__(self, m: MLPForward) -> None:
        lin = [mod for mod in m.net if isinstance(mod, torch.nn.Linear)]
        w = [x.weight.detach().double().numpy().copy() for x in lin]
        b = [x.bias.detach().double().numpy().copy() for x in lin]
        mx, sx = m.x_scale.mean.astype(float), m.x_scale.std.astype(float)
        self.s = m.s
        W1s = w[0] / sx[None, :]  # the input scaling folded in: a1 = W1s (l - s) + b1
        self.b1 = b[0] - W1s @ mx
        self.W1s = W1s
        self.W1_cols = [np.ascontiguousarray(W1s[:, c]) for c in range(4)]
        self.W2, self.b2 = w[1], b[1]
        self.W3s = w[2] * m.y_scale.std.astype(float)[:, None]
        h = self.W2.shape[0]
        self.d1, self.d2, self.g, self.mid = (np.empty(h) for _ in range(4))
        self.JT = np.empty((4, 3))  # J transposed: one contiguous row per cable
        self.JT_rows = [self.JT[c] for c in range(4)]
        self.JT_T = self.JT.T  # views made once: each new view is an allocation
        self.l = np.empty(4)
        self.s4 = np.full(4, self.s)  # arrays, not Python floats: a scalar operand of a
        self.ones = np.ones(h)  # ufunc is converted to an array on every call

    def __call__(self, lengths_mm: np.ndarray, out: np.ndarray | None) -> np.ndarray:
        if not isinstance(lengths_mm, np.ndarray):
            lengths_mm = np.asarray(lengths_mm, dtype=float)
        if lengths_mm.shape != (4,):
            raise ValueError(f"cable lengths must have shape (4,) in mm, got {lengths_mm.shape}")
        np.subtract(lengths_mm, self.s4, out=self.l)
        li = self.l.item
        if not math.isfinite(li(0) + li(1) + li(2) + li(3)):
            raise ValueError(f"cable lengths must be finite (mm), got {lengths_mm!r}")
        if out is None:
            out = np.empty((3, 4))
        d1, d2, g, mid = self.d1, self.d2, self.g, self.mid
        np.dot(self.W1s, self.l, out=d1)  # d1 <- a1, then tanh'(a1) = 1 - tanh(a1)^2
        np.add(d1, self.b1, out=d1)
        np.tanh(d1, out=d1)
        np.dot(self.W2, d1, out=d2)
        np.add(d2, self.b2, out=d2)
        np.tanh(d2, out=d2)
        np.multiply(d1, d1, out=d1)
        np.subtract(self.ones, d1, out=d1)
        np.multiply(d2, d2, out=d2)
        np.subtract(self.ones, d2, out=d2)
        for c in (0, 1, 2, 3):
            np.multiply(self.W1_cols[c], d1, out=g)
            np.dot(self.W2, g, out=mid)
            np.multiply(mid, d2, out=mid)
            np.dot(self.W3s, mid, out=self.JT_rows[c])
        np.copyto(out, self.JT_T)
        return out


@dataclass
class GridResult:
    """Best model of a grid search and the validation error (mean Euclidean, mm) of each point."""

    model: RBFForward | MLPForward
    best: dict[str, float]
    table: list[dict[str, float]]


def _val_err(model: RBFForward | MLPForward, val: tuple[np.ndarray, np.ndarray]) -> float:
    return mean_errors(model.predict(val[0]), val[1])["euclid"]


def _pick(models: list[RBFForward | MLPForward], table: list[dict[str, float]],
          tol: float) -> GridResult:
    """The first (smallest) grid point within (1 + tol) of the lowest validation error."""
    lowest = min(row["val_euclid_mm"] for row in table)
    for m, row in zip(models, table, strict=True):
        if row["val_euclid_mm"] <= (1.0 + tol) * lowest:
            return GridResult(m, row, table)
    raise AssertionError("unreachable")  # pragma: no cover


def grid_search_rbf(s_mm: float, train: tuple[np.ndarray, np.ndarray],
                    val: tuple[np.ndarray, np.ndarray],
                    centres: Sequence[int] = (10, 20, 40, 80, 160, 320),
                    widths: Sequence[float] = (0.1, 0.2, 0.35, 0.5, 0.75, 1.0, 1.5, 2.0),
                    seed: int = 0, tol: float = 0.01) -> GridResult:
    """Pick (number of centres, width) by the validation split's mean Euclidean error.

    ``train`` and ``val`` are (lengths (N, 4), tips (N, 3)) in mm. The error levels off at the
    tracker noise once there are enough centres, so the simplest network within ``tol``
    (relative) of the lowest error wins: fewest centres, then the widest (smoothest) kernel, as
    a random validation split cannot see how well a net interpolates between the data circles.
    ``tol=0``: the lowest error.
    """
    models: list[RBFForward | MLPForward] = []
    table: list[dict[str, float]] = []
    for p in sorted(centres):
        for w in sorted(widths, reverse=True):
            m = RBFForward(s_mm, p, w, seed).fit(*train)
            models.append(m)
            table.append({"n_centres": p, "sigma": w, "val_euclid_mm": _val_err(m, val)})
    return _pick(models, table, tol)


def grid_search_mlp(s_mm: float, train: tuple[np.ndarray, np.ndarray],
                    val: tuple[np.ndarray, np.ndarray], hidden: Sequence[int] = (8, 16, 32),
                    epochs: int = 300, seed: int = 0, tol: float = 0.01) -> GridResult:
    """Pick the hidden width of :class:`MLPForward` by the validation mean Euclidean error
    (the smallest within ``tol`` of the lowest, as :func:`grid_search_rbf`)."""
    models: list[RBFForward | MLPForward] = []
    table: list[dict[str, float]] = []
    for h in sorted(hidden):
        m = MLPForward(s_mm, h, epochs=epochs, seed=seed).fit(*train)
        models.append(m)
        table.append({"hidden": h, "val_euclid_mm": _val_err(m, val)})
    return _pick(models, table, tol)
