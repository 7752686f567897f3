"""MLPForward.jacobian: analytic d tip / d cable length against central finite differences."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from controller.kinematics import cable_lengths_from_angles
from controller.models.fkm import MLPForward
from tests._fkm import cc_fitted_mlp
from tests.tick_alloc import tick_alloc_bytes

S, D = 200.0, 8.0


@pytest.fixture(scope="module")
def fkm() -> MLPForward:
    return cc_fitted_mlp(300, hidden=12, epochs=15, seed=1, data_seed=3)


def _predict64(m: MLPForward, lengths: np.ndarray) -> np.ndarray:
    """The model's map in float64 (a double copy of its net), for finite differences."""
    net = copy.deepcopy(m.net).double()
    with torch.no_grad():
        z = torch.from_numpy(m.x_scale(lengths - m.s))
        return m.y_scale.inverse(net(z).numpy())


def test_jacobian_matches_finite_differences(fkm):
    rng = np.random.default_rng(0)
    for _ in range(5):
        theta, phi = rng.uniform(0.05, 0.9), rng.uniform(-np.pi, np.pi)
        l0 = cable_lengths_from_angles(np.array([theta]), np.array([phi]), S, D)[0]
        h = 1e-5
        probes = np.concatenate([l0 + h * np.eye(4), l0 - h * np.eye(4)])
        tips = _predict64(fkm, probes)
        fd = ((tips[:4] - tips[4:]) / (2 * h)).T  # (3, 4)
        J = fkm.jacobian(l0)
        assert J.shape == (3, 4)
        assert np.abs(J).max() > 0.5  # a bent robot moves mm per mm of cable
        np.testing.assert_allclose(J, fd, rtol=1e-5, atol=1e-6)


def test_jacobian_out_buffer_and_no_allocation(fkm):
    l0 = np.full(4, S) + np.array([-2.0, 1.0, 2.0, -1.0])
    out = np.empty((3, 4))
    assert fkm.jacobian(l0, out) is out
    np.testing.assert_array_equal(out, fkm.jacobian(l0))
    growth, peak = tick_alloc_bytes(lambda: fkm.jacobian(l0, out), n=500)
    # below one numpy temporary (>= ~130 bytes): in a pytest-xdist worker that ran other tests
    # first a Python float or two per part were measured (32 / 104 bytes), never an array
    slack = 128
    assert growth <= slack and peak <= slack, (growth, peak)


def test_jacobian_refuses_bad_input(fkm):
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        fkm.jacobian(np.full(3, S))
    with pytest.raises(ValueError, match="finite"):
        fkm.jacobian(np.array([S, S, np.nan, S]))
    with pytest.raises(RuntimeError, match="before fit"):
        MLPForward(S, hidden=4).jacobian(np.full(4, S))


def test_jacobian_follows_refit(fkm):
    """A refit model's Jacobian is of the new weights, not a stale copy."""
    m = copy.deepcopy(fkm)
    l0 = np.full(4, S) + np.array([-3.0, 0.0, 3.0, 0.0])
    before = m.jacobian(l0).copy()
    with torch.no_grad():
        m.net[4].weight.mul_(2.0)
    m.refresh()
    np.testing.assert_allclose(m.jacobian(l0), 2.0 * before, rtol=1e-6)
