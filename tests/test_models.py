"""CCMINN and FNN: shapes, units, the CC layers against eq. (7), flat buffer, export, hot copy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from calibration.train import TrainConfig, cc_pretraining_set, evaluate, mape, pretrain_cc, train
from controller.kinematics import cable_lengths_from_tip, cc_factor
from controller.models import (
    CCMINN,
    FNN,
    CCMINNNumpy,
    FlatSwapper,
    FNNNumpy,
    copy_flat,
    make_inverse_model,
    script_and_warm,
)
from controller.models.ccminn import (
    cc_factor_py,
    cc_factor_scalar,
    cc_inspiration,
    set_cc_identity,
)

S, D = 200.0, 8.0


def _tips(n: int = 64, r_max: float = 110.0, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    r = r_max * np.sqrt(rng.uniform(0, 1, n))
    a = rng.uniform(-np.pi, np.pi, n)
    return torch.tensor(np.column_stack([r * np.cos(a), r * np.sin(a)]), dtype=torch.float32)


@pytest.mark.parametrize("cls", [CCMINN, FNN])
def test_output_shape_dtype_and_units(cls):
    m = cls(S, D, seed=1)
    tips = _tips(16)
    with torch.no_grad():
        out = m(tips)
        one = m(tips[:1])
    assert out.shape == (16, 4) and out.dtype == torch.float32
    assert one.shape == (1, 4)
    # the batch-1 path (scalar cubic in CCMINN) gives the batch path's numbers
    torch.testing.assert_close(one, out[:1], rtol=0, atol=1e-4)
    assert torch.isfinite(out).all()


def test_ccminn_untrained_output_is_cable_lengths_in_mm():
    """The CC inspiration (+1, times s) puts a fresh CCMINN's outputs near s mm already."""
    with torch.no_grad():
        out = CCMINN(S, D, seed=2)(_tips(200))
    assert torch.all((out > 0.7 * S) & (out < 1.3 * S))


def test_parameter_counts_are_comparable():
    c, f = CCMINN(S, D), FNN(S, D)
    assert c.n_params == sum(p.numel() for p in c.parameters())
    assert abs(c.n_params - f.n_params) <= 0.05 * c.n_params


def test_scalar_cubic_matches_kinematics():
    rng = np.random.default_rng(3)
    for r in np.concatenate([[0.0, 1e-3], rng.uniform(0, 140, 200)]):
        a = rng.uniform(-np.pi, np.pi)
        x, y = r * np.cos(a), r * np.sin(a)
        want = float(cc_factor(x, y, S, D))
        assert cc_factor_scalar(x, y, S, D) == pytest.approx(want, rel=1e-9)
        assert cc_factor_py(x, y, S, D) == pytest.approx(want, rel=1e-9)


def _cc_data(n: int = 300):
    """Constant-curvature pairs: exact tips and cable lengths from (theta, phi)."""
    from controller.kinematics import cable_lengths_from_angles, forward_tip

    rng = np.random.default_rng(4)
    theta = rng.uniform(0.0, 1.3, n)
    phi = rng.uniform(-np.pi, np.pi, n)
    return forward_tip(theta, phi, S), cable_lengths_from_angles(theta, phi, S, D)


def test_cc_inspiration_layer_is_eq7_on_cc_data():
    """With J = X/s, W1 = I and W2 = 0, s * gamma is eq. (7) (k = 0): tanh is linear here."""
    tip, lengths = _cc_data()
    x = torch.tensor(tip[:, 0])
    y = torch.tensor(tip[:, 1])
    X = torch.stack([-x, -y, x, y], dim=1) / S
    k = torch.tensor(cc_factor(tip[:, 0], tip[:, 1], S, D)).unsqueeze(1)
    eye = torch.eye(4, dtype=torch.float64)
    gamma = cc_inspiration(X, k, eye, torch.zeros(4, 4, dtype=torch.float64))
    eq7 = cable_lengths_from_tip(tip[:, 0], tip[:, 1], S, D)
    np.testing.assert_allclose(S * gamma.numpy(), eq7, atol=0.02)
    # and eq. (7) (cubic z) is the CC model to within the atan approximation of eq. (6)
    assert np.max(np.abs(S * gamma.numpy() - lengths)) < 0.2
    # the W2 terms cancel to first order: a small W2 leaves gamma unchanged to ~(W2 J)^3
    w2 = 0.05 * torch.ones(4, 4, dtype=torch.float64)
    gamma2 = cc_inspiration(X, k, eye, w2)
    assert torch.max(torch.abs(gamma2 - gamma)) < 1e-5
    # and the layer really uses k: doubling it doubles the bending part
    gamma3 = cc_inspiration(X, 2 * k, eye, torch.zeros(4, 4, dtype=torch.float64))
    np.testing.assert_allclose((gamma3 - 1).numpy(), 2 * (gamma - 1).numpy(), rtol=0.02)


@pytest.mark.learned
@pytest.mark.parametrize("name", ["ccminn", "ccminn-pull"])
def test_ccminn_with_cc_identity_weights_reproduces_eq7(name):
    tip, lengths = _cc_data()
    m = make_inverse_model(name, S, D)
    set_cc_identity(m)
    with torch.no_grad():
        out = m(torch.tensor(tip[:, :2], dtype=torch.float32)).double().numpy()
    eq7 = cable_lengths_from_tip(tip[:, 0], tip[:, 1], S, D)
    np.testing.assert_allclose(out, eq7, atol=0.05)  # float32 around 200 mm: ~1e-5 relative
    assert np.max(np.abs(out - lengths)) < 0.25


@pytest.mark.parametrize("name", ["ccminn", "ccminn-pull", "fnn"])
def test_numpy_twin_matches_torch(name):
    m = make_inverse_model(name, S, D, seed=5)
    tips = _tips(32)
    twin = (CCMINNNumpy(m.flat.numpy(), S, D, pull_input=m.pull_input) if name != "fnn"
            else FNNNumpy(m.flat.numpy(), S))
    with torch.no_grad():
        ref = m(tips).numpy()
    np.testing.assert_allclose(twin(tips.numpy().astype(float)), ref, atol=2e-3)
    np.testing.assert_allclose(twin(tips[:1].numpy().astype(float)), ref[:1], atol=2e-3)


def test_parameters_are_views_of_flat_buffer():
    m = CCMINN(S, D, seed=6)
    m.check_aliasing()
    before = m.get_flat()
    opt = torch.optim.SGD(m.parameters(), lr=0.1)
    loss = m(_tips(8)).sum()
    loss.backward()
    opt.step()
    after = m.get_flat()
    assert not np.array_equal(before, after)  # the optimiser's in-place step lands in flat
    np.testing.assert_allclose(after, before - 0.1 * m.grad_vector(), atol=1e-6)
    with pytest.raises(RuntimeError, match="aliases"):
        m.double().check_aliasing()


@pytest.mark.parametrize("name", ["ccminn", "ccminn-pull", "fnn"])
def test_export_and_hot_copy(name):
    src = make_inverse_model(name, S, D, seed=7)
    other = make_inverse_model(name, S, D, seed=8)
    live = make_inverse_model(name, S, D, seed=7)
    tips = _tips(8)
    scripted = script_and_warm(live, tips[:1], warmup=3)
    assert isinstance(scripted, torch.jit.ScriptModule)
    with torch.no_grad():
        torch.testing.assert_close(scripted(tips), src(tips))
        old = scripted(tips[:1]).clone()
        copy_flat(scripted, other.get_flat())  # the new vector reaches the scripted graph
        torch.testing.assert_close(scripted(tips), other(tips))
        assert not torch.allclose(scripted(tips[:1]), old)
        FlatSwapper(scripted).adopt(src.get_flat())  # the loop's path: one numpy copy
        torch.testing.assert_close(scripted(tips), src(tips))


def test_hot_copy_refuses_bad_vectors():
    m = CCMINN(S, D)
    good = m.get_flat()
    with pytest.raises(ValueError, match="shape"):
        copy_flat(m, good[:-1])
    bad = good.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        copy_flat(m, bad)
    with pytest.raises(ValueError, match="dtype"):
        copy_flat(m, good.astype(np.int32))
    with pytest.raises(ValueError, match="expected"):
        FlatSwapper(m).adopt(good[:10])
    np.testing.assert_array_equal(m.get_flat(), good)


def test_bad_geometry_and_unknown_model_refused():
    with pytest.raises(ValueError, match="D_mm"):
        CCMINN(200.0, 0.0)
    with pytest.raises(ValueError, match="unknown inverse model"):
        make_inverse_model("lstm", S, D)


def test_mape_is_eq10():
    pred = torch.tensor([[101.0, 198.0]])
    true = torch.tensor([[100.0, 200.0]])
    assert float(mape(pred, true)) == pytest.approx(100.0 * (1 / 100 + 2 / 200) / 2)


@pytest.mark.learned
def test_training_reduces_mape_and_is_seeded(rig):
    data = cc_pretraining_set(rig, n=100, seed=1)
    cfg = TrainConfig(epochs=3, batch_size=10, lr=3e-3, seed=0)
    runs = []
    for _ in range(2):
        m = CCMINN(S, D, seed=0)
        runs.append(train(m, data, data, cfg, progress=False))
    h = runs[0]
    assert len(h.train_loss) == cfg.epochs + 1
    assert h.test_loss[-1] < 0.5 * h.test_loss[0]
    assert runs[0].train_loss == runs[1].train_loss  # fixed seeds: identical runs


@pytest.mark.learned
def test_cc_pretraining_brings_fnn_near_cc(rig):
    m = FNN(S, D, seed=0)
    data = cc_pretraining_set(rig, n=100, seed=0)
    before = evaluate(m, data)
    after = pretrain_cc(m, rig, TrainConfig(batch_size=1, lr=1e-2))
    assert before > 90.0  # a fresh FNN outputs ~0 mm
    assert after < 0.3 * before
