"""Forward kinematic models: CC round trip, MLP and RBF fits, grid search."""

from __future__ import annotations

import numpy as np
import pytest

from controller.kinematics import cable_lengths_from_angles, cable_lengths_from_tip, forward_tip
from controller.models.fkm import (
    CCForward,
    MLPForward,
    RBFForward,
    grid_search_rbf,
    mean_errors,
)

pytestmark = pytest.mark.learned  # rerun on another CPU's code paths: tests/test_cpu_paths.py

S, D = 200.0, 8.0


def _cc_pairs(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0.0, 1.2, n)
    phi = rng.uniform(-np.pi, np.pi, n)
    return cable_lengths_from_angles(theta, phi, S, D), forward_tip(theta, phi, S)


def test_cc_forward_round_trip():
    """tip -> eq. (7) cable lengths (exact z) -> CC forward model -> the same tip."""
    lengths, tips = _cc_pairs(200, 0)
    back = CCForward(S, D).predict(
        cable_lengths_from_tip(tips[:, 0], tips[:, 1], S, D, exact=True))
    np.testing.assert_allclose(back, tips, atol=1e-6)
    np.testing.assert_allclose(CCForward(S, D).predict(lengths), tips, atol=1e-9)


def test_rbf_learns_cc_forward_map():
    train = _cc_pairs(600, 1)
    test = _cc_pairs(200, 2)
    m = RBFForward(S, n_centres=160, sigma=1.0).fit(*train)
    err = mean_errors(m.predict(test[0]), test[1])
    assert err["euclid"] < 0.5  # mm, on a ~200 mm workspace
    coarse = RBFForward(S, n_centres=3, sigma=1.0).fit(*train)
    assert mean_errors(coarse.predict(test[0]), test[1])["euclid"] > 2 * err["euclid"]


def test_mlp_learns_cc_forward_map_and_round_trips():
    train = _cc_pairs(600, 3)
    m = MLPForward(S, hidden=16, epochs=60, lr=1e-2, batch_size=32).fit(*train)
    # forward model round trip: desired tips -> CC inverse -> learned forward -> tips
    _, tips = _cc_pairs(100, 4)
    lengths = cable_lengths_from_tip(tips[:, 0], tips[:, 1], S, D, exact=True)
    err = mean_errors(m.predict(lengths), tips)
    assert err["euclid"] < 2.0
    untrained = MLPForward(S, hidden=16, epochs=0).fit(*train)
    assert mean_errors(untrained.predict(lengths), tips)["euclid"] > 5 * err["euclid"]


def test_grid_search_picks_validation_minimum():
    train = _cc_pairs(400, 5)
    val = _cc_pairs(100, 6)
    g = grid_search_rbf(S, train, val, centres=(5, 40, 160), widths=(0.3, 1.0), tol=0.0)
    assert len(g.table) == 6
    best = min(g.table, key=lambda r: r["val_euclid_mm"])
    assert g.best == best
    assert (g.model.n_centres, g.model.sigma) == (best["n_centres"], best["sigma"])
    assert np.isclose(_val(g.model, val), best["val_euclid_mm"])
    # with a tolerance the smallest network close enough to the best wins
    loose = grid_search_rbf(S, train, val, centres=(5, 40, 160), widths=(0.3, 1.0), tol=1e9)
    assert (loose.best["n_centres"], loose.best["sigma"]) == (5, 1.0)


def _val(model, val):
    return mean_errors(model.predict(val[0]), val[1])["euclid"]


def test_mean_errors_per_axis():
    e = mean_errors(np.array([[1.0, 0.0, 0.0], [0.0, -2.0, 0.0]]), np.zeros((2, 3)))
    assert e == {"x": 0.5, "y": 1.0, "z": 0.0, "euclid": 1.5}


def test_bad_inputs_refused():
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        CCForward(S, D).predict(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="tips must have shape"):
        RBFForward(S).fit(np.ones((50, 4)), np.zeros((50, 2)))
    with pytest.raises(RuntimeError, match="before fit"):
        RBFForward(S).predict(np.ones((2, 4)))
    with pytest.raises(ValueError, match="sigma"):
        RBFForward(S, sigma=0.0)
