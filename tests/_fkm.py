"""A small fitted forward model for the forward-model tests."""

from __future__ import annotations


def cc_fitted_mlp(n: int, hidden: int, epochs: int, seed: int, data_seed: int,
                  s_mm: float = 200.0, D_mm: float = 8.0):
    """A small MLPForward fitted on ``n`` random constant-curvature poses (bend 0-1 rad)."""
    import numpy as np

    from controller.kinematics import cable_lengths_from_angles, forward_tip
    from controller.models.fkm import MLPForward

    rng = np.random.default_rng(data_seed)
    theta, phi = rng.uniform(0.0, 1.0, n), rng.uniform(-np.pi, np.pi, n)
    return MLPForward(s_mm, hidden=hidden, epochs=epochs, seed=seed).fit(
        cable_lengths_from_angles(theta, phi, s_mm, D_mm), forward_tip(theta, phi, s_mm))
