"""Constant-curvature kinematics of a single-segment tendon-driven manipulator.

Duan et al. (2025), eqs. (1)-(7). Frame B: origin at the base disk centre, z along the straight
backbone; tendon i (i = 1..4) at angle (i-1)*90 deg about z, at radius D.

* bending angle ``theta`` (rad, >= 0) and direction ``phi`` (rad) -> tip (x, y, z) in mm
* tip (x, y) -> z from eq. (5) (exact, iterative) or eq. (6) (cubic, closed form)
* cable lengths eq. (1): l_i = s + delta_i, delta = [-thD cos phi, -thD sin phi, thD cos phi,
  thD sin phi]; delta_i < 0 means tendon i is pulled in.
* eq. (7): l = (2 s D / L^2) X + s with X = [-x, -y, x, y] and L^2 = x^2 + y^2 + z^2.

The numpy functions take arrays of any shape (vectorised over leading axes). The ``*_t``
functions are the same maths in torch, scriptable (TorchScript) and differentiable.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = [
    "ATAN_APPROX",
    "angles_from_cable_lengths",
    "angles_from_tip",
    "cable_lengths_from_angles",
    "cable_lengths_from_tip",
    "cable_lengths_from_tip_t",
    "cable_lengths_spacer_disks",
    "cc_factor",
    "cc_factor_t",
    "forward_tip",
    "tip_from_cable_lengths",
    "z_cubic",
    "z_cubic_t",
    "z_exact",
]

ATAN_APPROX = 0.281  # eq. (6): atan(u) ~ u / (1 + 0.28125 u^2), the paper's constant
TENDON_ANGLES = np.deg2rad([0.0, 90.0, 180.0, 270.0])
THETA_R_MAX = 2.331122370414423  # argmax of (1 - cos t)/t: theta * sin(theta) = 1 - cos(theta)


def forward_tip(theta: np.ndarray, phi: np.ndarray, s: float) -> np.ndarray:
    """Tip position (..., 3) in mm for bending angle ``theta`` and direction ``phi`` (rad)."""
    theta = np.asarray(theta, dtype=float)
    phi = np.asarray(phi, dtype=float)
    small = np.abs(theta) < 1e-6
    th = np.where(small, 1.0, theta)
    # (1 - cos t)/t and sin t/t with their series near t = 0
    a = np.where(small, theta / 2.0, (1.0 - np.cos(th)) / th)
    b = np.where(small, 1.0 - theta**2 / 6.0, np.sin(th) / th)
    r = s * a
    return np.stack([r * np.cos(phi), r * np.sin(phi), s * b], axis=-1)


def z_exact(x: np.ndarray, y: np.ndarray, s: float, iters: int = 60) -> np.ndarray:
    """z from eq. (5), s = (r^2 + z^2)/r * atan(r/z), solved by bisection (reference only).

    The tip lies on the arc: r = s (1 - cos theta)/theta, z = s sin(theta)/theta. r grows
    monotonically with theta up to THETA_R_MAX, which makes bisection on z in (-s, s] safe.
    """
    r = np.hypot(np.asarray(x, float), np.asarray(y, float))
    # parametrise by theta: r = s(1-cos t)/t increases on (0, THETA_R_MAX): invert r(theta)
    lo = np.zeros_like(r)
    hi = np.full_like(r, THETA_R_MAX)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        rm = s * (1.0 - np.cos(mid)) / np.where(mid == 0, 1.0, mid)
        go_up = rm < r
        lo = np.where(go_up, mid, lo)
        hi = np.where(go_up, hi, mid)
    theta = 0.5 * (lo + hi)
    return np.where(r == 0, s, s * np.sin(theta) / np.where(theta == 0, 1.0, theta))


def z_cubic(x: np.ndarray, y: np.ndarray, s: float) -> np.ndarray:
    """z from the cubic eq. (6), z^3 - s z^2 + r^2 z - 0.281 s r^2 = 0, in closed form.

    With z = s w and rho = r/s the cubic is w^3 - w^2 + rho^2 w - 0.281 rho^2 = 0; the root that
    continues w = 1 at rho = 0 is its largest real root. Depressed form w = t + 1/3:
    t^3 + p t + q = 0, p = rho^2 - 1/3, q = -2/27 + (1/3 - 0.281) rho^2.
    """
    rho2 = (np.asarray(x, float) ** 2 + np.asarray(y, float) ** 2) / (s * s)
    return s * _largest_root_np(rho2)


@np.errstate(over="ignore", invalid="ignore", divide="ignore")
def _largest_root_np(rho2: np.ndarray) -> np.ndarray:
    p = rho2 - 1.0 / 3.0
    q = -2.0 / 27.0 + (1.0 / 3.0 - ATAN_APPROX) * rho2
    disc = (q / 2.0) ** 2 + (p / 3.0) ** 3
    neg_p = np.maximum(-p, 1e-300)
    m = 2.0 * np.sqrt(neg_p / 3.0)
    # three real roots (disc <= 0, p < 0): trigonometric form, largest root k = 0
    arg_c = np.clip(3.0 * q / (p - 1e-300) * np.sqrt(3.0 / neg_p) / 2.0, -1.0, 1.0)
    t_trig = m * np.cos(np.arccos(arg_c) / 3.0)
    # one real root with p < 0: hyperbolic form
    arg_h = np.maximum(-3.0 * np.abs(q) / (2.0 * (p - 1e-300)) * np.sqrt(3.0 / neg_p), 1.0)
    t_hyp = -np.sign(q) * m * np.cosh(np.arccosh(arg_h) / 3.0)
    # one real root with p > 0: sinh form
    pos_p = np.maximum(p, 1e-300)
    mp = 2.0 * np.sqrt(pos_p / 3.0)
    t_sinh = -mp * np.sinh(np.arcsinh(3.0 * q / (2.0 * pos_p) * np.sqrt(3.0 / pos_p)) / 3.0)
    t = np.where(p >= 0, t_sinh, np.where(disc <= 0, t_trig, t_hyp))
    return t + 1.0 / 3.0


def cc_factor(x: np.ndarray, y: np.ndarray, s: float, D: float, exact: bool = False
              ) -> np.ndarray:
    """The eq. (7) factor 2 s D / L^2 with L^2 = x^2 + y^2 + z^2 (1/mm... times mm: 1/mm * mm).

    ``exact`` takes z from eq. (5) instead of the cubic eq. (6).
    """
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    z = z_exact(x, y, s) if exact else z_cubic(x, y, s)
    return 2.0 * s * D / (x * x + y * y + z * z)


def cable_lengths_from_tip(x: np.ndarray, y: np.ndarray, s: float, D: float,
                           exact: bool = False) -> np.ndarray:
    """Eq. (7) with k = 0: cable lengths (..., 4) in mm for a desired tip (x, y) in mm."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    k = cc_factor(x, y, s, D, exact)
    X = np.stack([-x, -y, x, y], axis=-1)
    return k[..., None] * X + s


def angles_from_tip(x: np.ndarray, y: np.ndarray, s: float, exact: bool = True
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Bending angle theta = 2 atan(r/z) and direction phi = atan2(y, x) (rad) from a tip."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    z = z_exact(x, y, s) if exact else z_cubic(x, y, s)
    r = np.hypot(x, y)
    return 2.0 * np.arctan2(r, z), np.arctan2(y, x)


def cable_lengths_from_angles(theta: np.ndarray, phi: np.ndarray, s: float, D: float
                              ) -> np.ndarray:
    """Eq. (1): cable lengths (..., 4) in mm."""
    theta = np.asarray(theta, float)
    phi = np.asarray(phi, float)
    c = theta * D * np.cos(phi)
    d = theta * D * np.sin(phi)
    return np.stack([-c, -d, c, d], axis=-1) + s


def cable_lengths_spacer_disks(theta: np.ndarray, phi: np.ndarray, s: float, D: float,
                               n_segments: int) -> np.ndarray:
    """Cable lengths (..., 4) in mm of a CC arc whose tendons run straight between disks.

    The spacer-disk form of eq. (1): with ``n_segments`` equal segments each tendon piece is the
    chord 2 (s/theta - D cos(phi - alpha_i)) sin(theta / 2n). It tends to eq. (1) as n grows.
    """
    theta = np.asarray(theta, float)[..., None]
    phi = np.asarray(phi, float)[..., None]
    small = np.abs(theta) < 1e-9
    th = np.where(small, 1.0, theta)
    d = D * np.cos(phi - TENDON_ANGLES)
    chord = 2.0 * n_segments * np.sin(th / (2 * n_segments)) * (s / th - d)
    return np.where(small, s - theta * d, chord)


def angles_from_cable_lengths(lengths: np.ndarray, s: float, D: float
                              ) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of eq. (1) in least squares over the 4 tendons: (theta, phi) in rad."""
    dl = np.asarray(lengths, float) - s
    c = 0.5 * (dl[..., 2] - dl[..., 0])  # theta D cos phi
    d = 0.5 * (dl[..., 3] - dl[..., 1])  # theta D sin phi
    return np.hypot(c, d) / D, np.arctan2(d, c)


def tip_from_cable_lengths(lengths: np.ndarray, s: float, D: float) -> np.ndarray:
    """Constant-curvature forward kinematics: tip (..., 3) in mm from cable lengths in mm."""
    theta, phi = angles_from_cable_lengths(lengths, s, D)
    return forward_tip(theta, phi, s)


# ----------------------------------------------------------------------------- torch, scriptable


@torch.jit.script
def z_cubic_t(x: torch.Tensor, y: torch.Tensor, s: float) -> torch.Tensor:
    """Torch version of :func:`z_cubic` (mm); finite gradients everywhere, r = 0 included."""
    rho2 = (x * x + y * y) / (s * s)
    p = rho2 - 1.0 / 3.0
    q = -2.0 / 27.0 + (1.0 / 3.0 - 0.281) * rho2
    disc = (q / 2.0) ** 2 + (p / 3.0) ** 3
    neg_p = torch.clamp(-p, min=1e-12)
    m = 2.0 * torch.sqrt(neg_p / 3.0)
    eps = 1e-7
    arg_c = torch.clamp(3.0 * q / (-neg_p) * torch.sqrt(3.0 / neg_p) / 2.0, -1.0 + eps, 1.0 - eps)
    t_trig = m * torch.cos(torch.acos(arg_c) / 3.0)
    arg_h = torch.clamp(3.0 * torch.abs(q) / (2.0 * neg_p) * torch.sqrt(3.0 / neg_p), min=1.0 + eps)
    t_hyp = -torch.sign(q) * m * torch.cosh(torch.acosh(arg_h) / 3.0)
    pos_p = torch.clamp(p, min=1e-12)
    mp = 2.0 * torch.sqrt(pos_p / 3.0)
    t_sinh = -mp * torch.sinh(torch.asinh(3.0 * q / (2.0 * pos_p) * torch.sqrt(3.0 / pos_p)) / 3.0)
    t = torch.where(p >= 0, t_sinh, torch.where(disc <= 0, t_trig, t_hyp))
    return s * (t + 1.0 / 3.0)


@torch.jit.script
def cc_factor_t(x: torch.Tensor, y: torch.Tensor, s: float, D: float) -> torch.Tensor:
    """Torch version of :func:`cc_factor` with the cubic z: 2 s D / L^2."""
    z = z_cubic_t(x, y, s)
    return 2.0 * s * D / (x * x + y * y + z * z)


@torch.jit.script
def cable_lengths_from_tip_t(x: torch.Tensor, y: torch.Tensor, s: float, D: float
                             ) -> torch.Tensor:
    """Torch version of :func:`cable_lengths_from_tip` (cubic z): (..., 4) in mm."""
    k = cc_factor_t(x, y, s, D)
    X = torch.stack([-x, -y, x, y], dim=-1)
    return k.unsqueeze(-1) * X + s
