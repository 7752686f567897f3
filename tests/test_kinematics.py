"""Constant-curvature kinematics (Duan et al. 2025, eqs. 1-7) against independent references."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import brentq

from controller import kinematics as K

S, D = 200.0, 8.0


def _z_eq5_brentq(r: float, s: float) -> float:
    """Numerical root of eq. (5): s = (r^2 + z^2)/r * atan(r/z) for the tip on the arc."""
    if r == 0:
        return s
    # theta = 2 atan(r/z) in (0, THETA_R_MAX): solve s(1-cos t)/t = r for theta, then z
    theta = brentq(lambda t: s * (1 - np.cos(t)) / t - r, 1e-12, K.THETA_R_MAX)
    return s * np.sin(theta) / theta


@pytest.mark.parametrize("r", [0.0, 5.0, 30.0, 60.0, 90.0, 120.0, 140.0])
def test_z_exact_matches_numerical_root_of_eq5(r):
    z = float(K.z_exact(np.array(r), np.array(0.0), S))
    assert z == pytest.approx(_z_eq5_brentq(r, S), abs=1e-9)
    if r > 0:  # and the point satisfies eq. (5) itself
        assert (r * r + z * z) / r * np.arctan2(r, z) == pytest.approx(S, rel=1e-9)


def test_cubic_is_a_root_of_eq6_and_close_to_eq5():
    r = np.linspace(0.0, 120.0, 241)
    z = K.z_cubic(r, np.zeros_like(r), S)
    resid = z**3 - S * z**2 + r**2 * z - K.ATAN_APPROX * S * r**2
    assert np.max(np.abs(resid)) < 1e-6 * S**3
    # the atan approximation costs a few mm at most inside the workspace
    assert np.max(np.abs(z - K.z_exact(r, np.zeros_like(r), S))) < 2.5


def test_forward_then_inverse_round_trip():
    rng = np.random.default_rng(0)
    theta = rng.uniform(0.0, 2.0, 200)
    phi = rng.uniform(-np.pi, np.pi, 200)
    tip = K.forward_tip(theta, phi, S)
    th2, ph2 = K.angles_from_tip(tip[:, 0], tip[:, 1], S)
    assert np.allclose(th2, theta, atol=1e-7)
    assert np.allclose(np.angle(np.exp(1j * (ph2 - phi))), 0.0, atol=1e-7)
    lengths = K.cable_lengths_from_angles(theta, phi, S, D)
    assert np.allclose(K.tip_from_cable_lengths(lengths, S, D), tip, atol=1e-6)


def test_eq1_signs_and_eq7_equivalence():
    # bending towards +x pulls tendon 1 (at 0 deg) in and releases tendon 3
    lengths = K.cable_lengths_from_angles(np.array(0.5), np.array(0.0), S, D)
    assert lengths[0] < S < lengths[2]
    assert lengths[1] == pytest.approx(S) and lengths[3] == pytest.approx(S)
    # eq. (7) with the exact z equals eq. (1) of the exact angles
    x, y = np.array([40.0, -70.0]), np.array([25.0, 10.0])
    th, ph = K.angles_from_tip(x, y, S)
    assert np.allclose(K.cable_lengths_from_tip(x, y, S, D, exact=True),
                       K.cable_lengths_from_angles(th, ph, S, D), atol=1e-9)


def test_spacer_disk_lengths_tend_to_eq1():
    th, ph = np.array(1.2), np.array(0.3)
    ref = K.cable_lengths_from_angles(th, ph, S, D)
    errs = [np.max(np.abs(K.cable_lengths_spacer_disks(th, ph, S, D, n) - ref))
            for n in (5, 10, 40)]
    assert errs[0] > errs[1] > errs[2] and errs[2] < 0.05
    assert np.allclose(K.cable_lengths_spacer_disks(np.array(0.0), ph, S, D, 10), S)


def test_vectorised_over_leading_axes():
    x = np.full((3, 5), 30.0)
    y = np.linspace(-20, 20, 15).reshape(3, 5)
    assert K.cable_lengths_from_tip(x, y, S, D).shape == (3, 5, 4)


def test_torch_scripted_matches_numpy_and_is_differentiable():
    x = torch.linspace(-120.0, 120.0, 97, dtype=torch.float64, requires_grad=True)
    y = torch.linspace(60.0, -60.0, 97, dtype=torch.float64, requires_grad=True)
    lt = K.cable_lengths_from_tip_t(x, y, S, D)
    ln = K.cable_lengths_from_tip(x.detach().numpy(), y.detach().numpy(), S, D)
    assert np.allclose(lt.detach().numpy(), ln, atol=1e-9)
    lt.sum().backward()
    assert torch.all(torch.isfinite(x.grad)) and torch.all(torch.isfinite(y.grad))
    # at the axis too
    z0 = torch.zeros(1, dtype=torch.float64, requires_grad=True)
    K.cable_lengths_from_tip_t(z0, z0, S, D).sum().backward()
    assert torch.all(torch.isfinite(z0.grad))


def test_usable_inside_a_torchscript_module():
    class Inverse(torch.nn.Module):
        def forward(self, xy: torch.Tensor) -> torch.Tensor:
            return K.cable_lengths_from_tip_t(xy[:, 0], xy[:, 1], 200.0, 8.0)

    mod = torch.jit.script(Inverse())
    xy = torch.tensor([[60.0, 0.0], [0.0, -40.0]], dtype=torch.float64)
    out = mod(xy).numpy()
    assert np.allclose(out, K.cable_lengths_from_tip(xy[:, 0].numpy(), xy[:, 1].numpy(), S, D))
