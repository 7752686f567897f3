"""FTRL-Proximal: TF's kernel, warm start, accumulator cap and reset."""

from __future__ import annotations

import numpy as np
import pytest

from controller.learning.ftrl import FtrlParams, FtrlProximal

pytestmark = pytest.mark.learned  # rerun on another CPU's code paths: tests/test_cpu_paths.py


def tf_apply_ftrl(var, accum, linear, grad, lr, l1, l2, lr_power):
    """Direct transcription of TF's ApplyFtrl<CPUDevice> (training_ops.cc), one step."""
    new_accum = accum + grad * grad
    if lr_power == -0.5:
        linear = linear + grad - (np.sqrt(new_accum) - np.sqrt(accum)) / lr * var
        y = np.sqrt(new_accum) / lr + 2 * l2
    else:
        linear = linear + grad - (new_accum ** -lr_power - accum ** -lr_power) / lr * var
        y = new_accum ** -lr_power / lr + 2 * l2
    x = l1 * np.sign(linear) - linear
    var = np.where(np.abs(linear) > l1, x / y, 0.0)
    return var, new_accum, linear


@pytest.mark.parametrize("lr_power", [-0.5, -0.3])
@pytest.mark.parametrize("l1", [0.0, 1.5])
def test_matches_tensorflow_kernel(lr_power: float, l1: float) -> None:
    rng = np.random.default_rng(7)
    n = 257
    params = FtrlParams(alpha=0.07, beta=0.4, l1=l1, l2=0.03, lr_power=lr_power,
                        max_accum=float("inf"))
    var = rng.normal(size=n)
    accum = rng.uniform(0.1, 2.0, size=n)
    linear = rng.normal(size=n)
    opt = FtrlProximal.from_state(var, accum, linear, params)
    l2_keras = params.l2 + params.beta / (2 * params.alpha)  # Keras folds beta into l2
    zeros = 0
    for _ in range(25):
        g = rng.normal(scale=3.0, size=n)
        var, accum, linear = tf_apply_ftrl(var, accum, linear, g, params.alpha, l1, l2_keras,
                                           lr_power)
        got = opt.step(g)
        np.testing.assert_allclose(opt.accum, accum, rtol=1e-12)
        np.testing.assert_allclose(opt.linear, linear, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(got, var, rtol=1e-6, atol=1e-7)
        zeros += int(np.sum(got == 0.0))
    assert (zeros > 0) == (l1 > 0)  # the L1 branch was taken where it exists


def test_warm_start_keeps_pretrained_weights() -> None:
    rng = np.random.default_rng(3)
    w = rng.normal(size=500).astype(np.float32)
    for l1 in (0.0, 0.05):
        opt = FtrlProximal(w, FtrlParams(alpha=0.05, beta=1.0, l1=l1, l2=0.01))
        after = opt.step(np.zeros(500))
        np.testing.assert_allclose(after, w, rtol=1e-6, atol=1e-7)
    # what TF's own start (z = 0) does to the same network: it wipes it
    cold = FtrlProximal.from_state(w, np.full(500, 0.1), np.zeros(500), FtrlParams())
    assert np.all(cold.step(np.zeros(500)) == 0.0)


def test_warm_started_step_is_adagrad_step_from_current_weights() -> None:
    rng = np.random.default_rng(4)
    w = rng.normal(size=64)
    p = FtrlParams(alpha=0.1, beta=0.5, l1=0.0, l2=0.0, initial_accumulator_value=0.2)
    opt = FtrlProximal(w, p)
    g = rng.normal(size=64)
    expected = w - g * p.alpha / (p.beta + np.sqrt(p.initial_accumulator_value + g * g))
    np.testing.assert_allclose(opt.step(g), expected, rtol=1e-5, atol=1e-6)


def test_reduces_mape_on_small_regression() -> None:
    rng = np.random.default_rng(11)
    X = np.c_[rng.uniform(-1, 1, size=(200, 3)), np.ones(200)]
    w_true = np.array([3.0, -2.0, 1.5, 20.0])
    y = X @ w_true  # positive targets (MAPE divides by them)

    def mape_and_grad(w):
        e = X @ w - y
        return 100 * np.mean(np.abs(e) / y), 100 * (np.sign(e) / y) @ X / len(y)

    w = np.array([2.0, -1.0, 1.0, 19.0])
    opt = FtrlProximal(w, FtrlParams(alpha=0.5, beta=1.0))
    before, _ = mape_and_grad(w)
    for _ in range(300):
        _, g = mape_and_grad(opt.weights.astype(float))
        opt.step(g)
    after, _ = mape_and_grad(opt.weights.astype(float))
    assert after < 0.2 * before


def test_accumulator_cap_keeps_steps_from_vanishing() -> None:
    g = np.full(4, 2.0)
    w0 = np.zeros(4)
    capped = FtrlProximal(w0, FtrlParams(alpha=0.1, beta=1.0, max_accum=16.0))
    free = FtrlProximal(w0, FtrlParams(alpha=0.1, beta=1.0, max_accum=float("inf")))
    for _ in range(200):
        wc_prev, wf_prev = capped.weights.astype(float), free.weights.astype(float)
        wc, wf = capped.step(g).astype(float), free.step(g).astype(float)
    assert np.all(capped.accum == 16.0)
    assert capped.saturated_fraction() == 1.0
    # capped: constant step alpha g / (beta + sqrt(cap)); uncapped: shrinks like 1/sqrt(t)
    np.testing.assert_allclose(wc_prev - wc, 0.1 * 2.0 / (1.0 + 4.0), rtol=1e-5)
    assert np.all(wf_prev - wf < 0.25 * (wc_prev - wc))


def test_reset_restarts_accumulator_and_keeps_weights() -> None:
    opt = FtrlProximal(np.ones(8), FtrlParams(alpha=0.1))
    for _ in range(50):
        opt.step(np.full(8, 3.0))
    w = opt.weights.copy()
    opt.reset()
    assert np.all(opt.accum == opt.params.initial_accumulator_value)
    np.testing.assert_allclose(opt.step(np.zeros(8)), w, rtol=1e-6)


@pytest.mark.parametrize("kw, word", [
    ({"alpha": 0.0}, "alpha"), ({"beta": -1.0}, "beta"), ({"l1": -0.1}, "l1"),
    ({"lr_power": 0.5}, "lr_power"), ({"max_accum": 0.01}, "max_accum"),
    ({"initial_accumulator_value": 0.0, "beta": 0.0}, "divides by zero"),
])
def test_bad_parameters_are_named(kw: dict, word: str) -> None:
    with pytest.raises(ValueError, match=word):
        FtrlParams(**kw)


def test_bad_vectors_are_refused() -> None:
    opt = FtrlProximal(np.zeros(3))
    with pytest.raises(ValueError, match="gradient has shape"):
        opt.step(np.zeros(4))
    with pytest.raises(ValueError, match="NaN"):
        opt.warm_start(np.array([0.0, np.nan, 1.0]))


def test_from_rig_config(rig) -> None:
    p = FtrlParams.from_config(rig.learning)
    assert (p.alpha, p.beta, p.l1, p.l2) == (rig.learning.ftrl_alpha, rig.learning.ftrl_beta,
                                             rig.learning.ftrl_l1, rig.learning.ftrl_l2)
