"""One full-batch online update of a CCMINN, compiled: MAPE gradient, momentum, FTRL, averaging.

Why: an update of the learner (``controller.learning.online_training``) is hundreds of full-pool
steps (500 by the measurements in docs/controller.md); in numpy one step of a 100-pair pool costs
~0.25-0.5 ms (some forty small array calls, each paying Python's overhead), too slow for the
200 ms goal of issue 5. Here the same array expressions are compiled by numba (the small matrix
products go to BLAS): ~0.15 ms per step, gradient and FTRL together, on this machine kind.

Per step t (the maths of ``controller.learning.ccminn_grad`` and ``controller.learning.ftrl``):

    g   = grad of eq. (10) (MAPE %, the whole pool) at the FTRL iterate w
    m   = mu m + (1 - mu) g                       m starts at 0
    FTRL-Proximal step with gradient m            FtrlProximal.step, TF's ApplyFtrl kernel
    sum += w   for t >= avg_start                 iterate average (online-to-batch)

Weights, accumulator and linear term are the optimiser's float64 arrays, updated in place.
Only the square-root accumulator power (``lr_power = -0.5``, TF's default) is compiled; the
caller falls back to numpy for any other.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["ccminn_mape_grad", "ccminn_sq_grad", "fit_full_batch", "refine_lbfgs", "warm_up"]

# No fast-math: with it (nsz, arcp, contract, afn, reassoc) LLVM vectorises and fuses by the
# CPU the kernels are compiled for, so the same update gave different weights on another CPU
# (NUMBA_CPU_NAME=generic); without it the kernels' own arithmetic is the same on every x86-64,
# and one update costs the same CPU time (docs/models.md, "Reproducibility across CPUs").


@njit(cache=True)
def _offsets(H: int) -> tuple[int, int, int, int, int, int, int, int, int, int, int]:
    o_fe1w = 0
    o_fe1b = o_fe1w + 4 * H
    o_fe2w = o_fe1b + H
    o_fe2b = o_fe2w + H * H
    o_nlip = o_fe2b + H
    o_lip = o_nlip + H * 4
    o_o1w = o_lip + H * 4
    o_o1b = o_o1w + 16
    o_o2w = o_o1b + 4
    o_o2b = o_o2w + 16
    return (o_fe1w, o_fe1b, o_fe2w, o_fe2b, o_nlip, o_lip, o_o1w, o_o1b, o_o2w, o_o2b,
            o_o2b + 4)


@njit(cache=True)
def _loss_grad(w: np.ndarray, H: int, X: np.ndarray, k: np.ndarray, y: np.ndarray, s: float,
               grad: np.ndarray, squared: bool) -> float:
    """Forward of CCMINN weights ``w`` on the pool and backward of its loss into ``grad``:
    MAPE (eq. 10, %) or, with ``squared``, the mean squared length error (mm^2)."""
    fe1w, fe1b, fe2w, fe2b, nlip, lip, o1w, o1b, o2w, o2b, _ = _offsets(H)
    n = X.shape[0]
    W1 = w[fe1w:fe1b].reshape((4, H))
    b1 = w[fe1b:fe2w]
    W2 = w[fe2w:fe2b].reshape((H, H))
    b2 = w[fe2b:nlip]
    Wn = w[nlip:lip].reshape((H, 4))
    Wl = w[lip:o1w].reshape((H, 4))
    Wo1 = w[o1w:o1b].reshape((4, 4))
    bo1 = w[o1b:o2w]
    Wo2 = w[o2w:o2b].reshape((4, 4))
    bo2 = w[o2b:o2b + 4]
    h = np.tanh(X @ W1 + b1)
    J = np.tanh(h @ W2 + b2)
    tA = np.tanh(k * (J @ Wn))
    B = J @ Wl
    tB = np.tanh(B)
    g = tA + tB - B + 1.0
    o = g @ Wo1 + bo1
    out = s * (o @ Wo2 + bo2)
    err = out - y
    if squared:
        loss = np.sum(err * err) / (n * 4)
        d_lin = (2.0 * s / (n * 4)) * err
    else:
        inv = 1.0 / np.abs(y)
        scale = 100.0 / (n * 4)
        loss = scale * np.sum(np.abs(err) * inv)
        d_lin = (s * scale) * np.sign(err) * inv
    grad[o2w:o2b] = (o.T @ d_lin).ravel()
    grad[o2b:o2b + 4] = d_lin.sum(axis=0)
    d_o = d_lin @ Wo2.T
    grad[o1w:o1b] = (g.T @ d_o).ravel()
    grad[o1b:o2w] = d_o.sum(axis=0)
    d_g = d_o @ Wo1.T
    d_a = d_g * (1.0 - tA * tA) * k
    d_b = -d_g * tB * tB
    grad[nlip:lip] = (J.T @ d_a).ravel()
    grad[lip:o1w] = (J.T @ d_b).ravel()
    d_2 = (d_a @ Wn.T + d_b @ Wl.T) * (1.0 - J * J)
    grad[fe2w:fe2b] = (h.T @ d_2).ravel()
    grad[fe2b:nlip] = d_2.sum(axis=0)
    d_1 = (d_2 @ W2.T) * (1.0 - h * h)
    grad[fe1w:fe1b] = (X.T @ d_1).ravel()
    grad[fe1b:fe2w] = d_1.sum(axis=0)
    return loss


@njit(cache=True)
def ccminn_mape_grad(w: np.ndarray, H: int, X: np.ndarray, k: np.ndarray, y: np.ndarray,
                     s: float, grad: np.ndarray) -> float:
    """MAPE (%) of CCMINN weights ``w`` (flat, float64) on inputs X (n, 4) (``ccminn_inputs``),
    k (n, 1) = 2sD/L^2 and lengths y (n, 4) mm; its gradient is written into ``grad``.

    The layers of ``CCMINNGrad.loss_and_grad``, as whole-pool array expressions."""
    return _loss_grad(w, H, X, k, y, s, grad, False)


@njit(cache=True)
def ccminn_sq_grad(w: np.ndarray, H: int, X: np.ndarray, k: np.ndarray, y: np.ndarray,
                   s: float, grad: np.ndarray) -> float:
    """Mean squared cable length error (mm^2) of CCMINN weights ``w`` on the pool (arguments as
    :func:`ccminn_mape_grad`); its gradient is written into ``grad``."""
    return _loss_grad(w, H, X, k, y, s, grad, True)


@njit(cache=True)
def fit_full_batch(w: np.ndarray, accum: np.ndarray, linear: np.ndarray, H: int,
                   X: np.ndarray, k: np.ndarray, y: np.ndarray, s: float, steps: int,
                   momentum: float, avg_start: int, alpha: float, l1: float, l2_eff: float,
                   max_accum: float, avg_out: np.ndarray) -> int:
    """``steps`` full-batch steps (see the module docstring) on w, accum, linear in place.

    ``avg_out`` receives the mean of the iterates from step ``avg_start`` (0-based) on; returns
    how many were averaged (0: ``avg_out`` is left at zero). FTRL as ``FtrlProximal.step``
    with ``lr_power = -0.5``: sigma = (sqrt(n_new) - sqrt(n)) / alpha, q = sqrt(n_new) / alpha
    + 2 l2_eff, w = (sign(z) l1 - z) / q where |z| > l1, else 0; n_new capped at max_accum.
    """
    P = w.shape[0]
    grad = np.empty(P)
    m = np.zeros(P)
    avg_out[:] = 0.0
    count = 0
    for t in range(steps):
        ccminn_mape_grad(w, H, X, k, y, s, grad)
        for i in range(P):
            gi = momentum * m[i] + (1.0 - momentum) * grad[i]
            m[i] = gi
            na = accum[i] + gi * gi
            if na > max_accum:
                na = max_accum
            sq_new = math.sqrt(na)
            sigma = (sq_new - math.sqrt(accum[i])) / alpha
            z = linear[i] + gi - sigma * w[i]
            linear[i] = z
            q = sq_new / alpha + 2.0 * l2_eff
            if l1 > 0.0:
                if abs(z) <= l1:
                    w[i] = 0.0
                else:
                    w[i] = ((l1 if z > 0 else -l1) - z) / q
            else:
                w[i] = -z / q
            accum[i] = na
        if t >= avg_start:
            count += 1
            for i in range(P):
                avg_out[i] += w[i]
    if count:
        for i in range(P):
            avg_out[i] /= count
    return count


@njit(cache=True)
def refine_lbfgs(w: np.ndarray, H: int, X: np.ndarray, k: np.ndarray, y: np.ndarray, s: float,
                 iterations: int, history: int) -> int:
    """Up to ``iterations`` L-BFGS iterations on the pool's mean squared length error, w in place.

    Direction by the two-loop recursion over the last ``history`` pairs (s_j = step,
    y_j = gradient change, rho_j = 1 / y_j.s_j; a pair with y.s <= 0 is not kept), initial
    Hessian y.s / y.y; step length by backtracking from 1 until the Armijo condition
    f(w + a d) <= f(w) + 1e-4 a g.d holds. Stops early when no step lowers the loss or the
    gradient vanishes; returns the iterations taken. Deterministic: no clock, no randomness.
    """
    P = w.shape[0]
    m = max(history, 1)
    S = np.zeros((m, P))
    Y = np.zeros((m, P))
    rho = np.zeros(m)
    a = np.zeros(m)
    g = np.empty(P)
    g_new = np.empty(P)
    w_new = np.empty(P)
    d = np.empty(P)
    f = _loss_grad(w, H, X, k, y, s, g, True)
    if not math.isfinite(f):
        return 0
    stored = 0
    newest = -1
    it = 0
    while it < iterations:
        gnorm2 = 0.0
        for i in range(P):
            d[i] = -g[i]
            gnorm2 += g[i] * g[i]
        if gnorm2 == 0.0:
            break
        for c in range(stored):  # newest to oldest
            j = (newest - c) % m
            a[j] = rho[j] * np.dot(S[j], d)
            d -= a[j] * Y[j]
        if stored:
            gamma = np.dot(S[newest], Y[newest]) / np.dot(Y[newest], Y[newest])
        else:
            gamma = 1.0 / math.sqrt(gnorm2)  # first step: unit length along -g
        d *= gamma
        for c in range(stored - 1, -1, -1):  # oldest to newest
            j = (newest - c) % m
            b = rho[j] * np.dot(Y[j], d)
            d += (a[j] - b) * S[j]
        gd = np.dot(g, d)
        if not gd < 0.0:  # not a descent direction: restart from the gradient
            stored = 0
            for i in range(P):
                d[i] = -g[i] / math.sqrt(gnorm2)
            gd = -math.sqrt(gnorm2)
        step = 1.0
        f_new = f
        accepted = False
        for _ in range(40):
            for i in range(P):
                w_new[i] = w[i] + step * d[i]
            f_new = _loss_grad(w_new, H, X, k, y, s, g_new, True)
            if math.isfinite(f_new) and f_new <= f + 1e-4 * step * gd:
                accepted = True
                break
            step *= 0.5
        if not accepted:
            break
        newest = (newest + 1) % m
        sy = 0.0
        for i in range(P):
            S[newest, i] = w_new[i] - w[i]
            Y[newest, i] = g_new[i] - g[i]
            sy += S[newest, i] * Y[newest, i]
        if sy > 0.0:
            rho[newest] = 1.0 / sy
            stored = min(stored + 1, m)
        else:
            newest = (newest - 1) % m
        w[:] = w_new
        g[:] = g_new
        f = f_new
        it += 1
    return it


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels on a tiny problem."""
    H = 2
    P = _offsets(H)[-1]
    w = np.full(P, 0.1)
    X = np.ones((1, 4))
    k = np.full((1, 1), 0.1)
    y = np.full((1, 4), 200.0)
    fit_full_batch(w, np.full(P, 0.1), np.zeros(P), H, X, k, y, 200.0, 1, 0.5, 0, 1e-3, 0.0,
                   0.0, 1e6, np.empty(P))
    refine_lbfgs(w, H, X, k, y, 200.0, 2, 2)
