"""The compiled full-batch update (controller.learning.ccminn_fit) against the numpy gradient,
autograd and FtrlProximal, what the update's momentum, averaging and fresh accumulator do in
Trainer, and the L-BFGS refinement of its candidate."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from benchmarks.learner import distorted_cc_pool, pretrained_weights
from controller.learning.ccminn_fit import (
    ccminn_mape_grad,
    ccminn_sq_grad,
    fit_full_batch,
    refine_lbfgs,
)
from controller.learning.ccminn_grad import CCMINNGrad
from controller.learning.ftrl import FtrlParams, FtrlProximal
from controller.learning.online_training import Trainer, TrainerSpec, tip_region
from controller.models import make_inverse_model

pytestmark = pytest.mark.learned  # rerun on another CPU's code paths: tests/test_cpu_paths.py


@pytest.fixture(scope="module")
def pretrained(rig) -> np.ndarray:
    return pretrained_weights(rig)


@pytest.fixture(scope="module")
def pool(rig):
    """A CCMINN, its numpy gradient on float64 weights, and prepared inputs of a 60-pair pool."""
    m = make_inverse_model("ccminn", rig.robot.length_mm, rig.robot.tendon_radius_mm, seed=3)
    w = m.get_flat().astype(np.float64)
    tips, lengths = distorted_cc_pool(60, diameter_mm=140.0)
    ref = CCMINNGrad(m, w)
    X, k = ref.inputs(tips)
    return m, w, X, k, lengths.astype(np.float64)


def tips_of(X: np.ndarray, s_mm: float, pull_input: bool) -> np.ndarray:
    """The tips (n, 2) mm of CCMINN inputs X = v = [-x, -y, x, y] / s (with the pull input
    X = v + max(v, 0): x / s = (X_3 - X_1) / 3)."""
    return (X[:, 2:] - X[:, :2]) / 3.0 * s_mm if pull_input else X[:, 2:] * s_mm


def _reference(m, w0, X, k, y, params: FtrlParams, steps: int, mu: float, avg_start: int):
    """The same update written with CCMINNGrad and FtrlProximal.step (numpy, float64)."""
    opt = FtrlProximal(w0, params)
    w_live = opt.arrays()[0]  # CCMINNGrad reads the optimiser's weights by reference
    grad = CCMINNGrad(m, w_live)
    mom = np.zeros_like(w0)
    total = np.zeros_like(w0)
    count = 0
    for t in range(steps):
        grad.loss_and_grad(X, k, y)
        mom = mu * mom + (1.0 - mu) * grad.grad
        opt.step(mom)
        if t >= avg_start:
            total += w_live
            count += 1
    return opt, (total / count if count else None)


def test_gradient_matches_the_numpy_gradient(pool) -> None:
    m, w, X, k, y = pool
    ref = CCMINNGrad(m, w.copy())
    loss_ref = ref.loss_and_grad(X, k, y)
    g = np.empty_like(w)
    loss = ccminn_mape_grad(w, m.hidden, X, k, y, float(m.s_mm), g)
    assert loss == pytest.approx(loss_ref, rel=1e-12)
    np.testing.assert_allclose(g, ref.grad, rtol=1e-9, atol=1e-12 * np.abs(ref.grad).max())


def _fit(pool, params: FtrlParams, steps: int, mu: float, avg_start: int):
    """``fit_full_batch`` from a fresh FTRL state: weights, accumulator, linear term, average,
    and the number of iterates averaged."""
    m, w, X, k, y = pool
    wk, acc, lin = (a.copy() for a in FtrlProximal(w, params).arrays())
    avg = np.empty_like(w)
    count = fit_full_batch(wk, acc, lin, m.hidden, X, k, y, float(m.s_mm), steps, mu, avg_start,
                           params.alpha, params.l1, params.l2_eff, params.max_accum, avg)
    return wk, acc, lin, avg, count


@pytest.mark.parametrize("params", [
    FtrlParams(alpha=1e-3, beta=1.0, initial_accumulator_value=0.1),
    FtrlParams(alpha=2e-3, beta=0.0, l1=1e-4, l2=1e-3, initial_accumulator_value=1e-8,
               max_accum=5.0),  # L1, L2 and a cap that binds
])
def test_steps_are_ftrl_proximal_steps(pool, params) -> None:
    m, w, X, k, y = pool
    steps = 25
    ref, _ = _reference(m, w, X, k, y, params, steps, mu=0.0, avg_start=steps)
    wk, acc, lin, _, count = _fit(pool, params, steps, 0.0, steps)
    assert count == 0
    rw, racc, rlin = ref.arrays()
    np.testing.assert_allclose(acc, racc, rtol=1e-9)
    np.testing.assert_allclose(lin, rlin, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(wk, rw, rtol=1e-9, atol=1e-12)
    assert not np.allclose(wk, w)  # it did move


def test_momentum_and_the_iterate_average(pool) -> None:
    m, w, X, k, y = pool
    params = FtrlParams(alpha=1e-3, beta=0.0, initial_accumulator_value=1e-8)
    steps, start = 30, 18
    ref, ref_avg = _reference(m, w, X, k, y, params, steps, mu=0.9, avg_start=start)
    wk, _, _, avg, count = _fit(pool, params, steps, 0.9, start)
    assert count == steps - start
    np.testing.assert_allclose(wk, ref.arrays()[0], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(avg, ref_avg, rtol=1e-9, atol=1e-12)
    assert not np.allclose(avg, wk)  # the average is not the last iterate


#: a travel of +-10 mm from the zero, for the tests of the travel check
TIGHT = {"tendon_min_mm": -10.0, "tendon_max_mm": 10.0}


def _full_batch_spec(rig, **kw) -> TrainerSpec:
    """FTRL alone unless ``refine_iterations`` is given (the numpy path has no refinement);
    then every pool is refined unless ``refine_below_mm`` is given."""
    ftrl = FtrlParams(alpha=1e-3, beta=0.0, initial_accumulator_value=1e-8)
    kw.setdefault("refine_iterations", 0)
    kw.setdefault("refine_below_mm", math.inf)
    return TrainerSpec.from_rig(rig, ftrl=ftrl, epochs_per_update=40, batch_size=100, **kw)


def test_compiled_and_numpy_updates_agree(rig, pretrained, monkeypatch) -> None:
    spec = _full_batch_spec(rig)
    tips, lengths = distorted_cc_pool(100)
    fast = Trainer(spec, pretrained)
    slow = Trainer(spec, pretrained)
    monkeypatch.setattr(slow, "_compiled_ok", lambda n: False)
    a, b = fast.update(tips, lengths), slow.update(tips, lengths)
    assert a.accepted and b.accepted and a.steps == b.steps == 40
    assert a.loss_after < 0.8 * a.loss_before
    # the numpy loop evaluates its gradients at float32 weights, the kernel at float64 ones
    assert a.loss_after == pytest.approx(b.loss_after, rel=2e-2)
    np.testing.assert_allclose(fast.weights, slow.weights, atol=5e-4)


def test_fresh_accumulator_keeps_learning_after_a_saturated_run(rig, pretrained) -> None:
    """A huge accumulator stands for a long run: FTRL's steps have shrunk to nothing. A fresh
    accumulator per update learns the next pool anyway; a kept one does not move."""
    tips, lengths = distorted_cc_pool(100)
    moved = {}
    for fresh in (True, False):
        tr = Trainer(_full_batch_spec(rig, fresh_accumulator=fresh), pretrained)
        tr.ftrl.accum[:] = 1e12
        tr.ftrl.warm_start(tr.ftrl.arrays()[0].copy())
        res = tr.update(tips, lengths)
        moved[fresh] = (res.loss_before - res.loss_after) / res.loss_before
    assert moved[True] > 0.2
    assert moved[False] < 0.05 * moved[True]  # only the accumulator cap lets it move at all


def test_averaged_candidate_is_the_mean_of_the_last_iterates(rig, pretrained) -> None:
    spec = _full_batch_spec(rig, momentum=0.0)
    tips, lengths = distorted_cc_pool(100)
    last = Trainer(replace(spec, average_share=0.0), pretrained)
    half = Trainer(replace(spec, average_share=0.5), pretrained)
    last.update(tips, lengths)
    half.update(tips, lengths)
    assert last.ftrl.steps == half.ftrl.steps == 40
    assert not np.allclose(last.weights, half.weights)
    # both start from the same iterates; the average has z re-derived so FTRL returns it
    np.testing.assert_allclose(half.ftrl.weights, half.weights, atol=1e-6)


def test_squared_error_gradient_matches_autograd(pool) -> None:
    m, _, X, k, y = pool
    md = make_inverse_model("ccminn", float(m.s_mm), float(m.D_mm), seed=5)
    w = md.get_flat().astype(np.float64)
    md = md.double()  # parameters in float64 (the flat buffer stays behind, so use the names)
    g = np.empty_like(w)
    loss = ccminn_sq_grad(w, m.hidden, X, k, y, float(m.s_mm), g)
    tips = torch.from_numpy(tips_of(X, float(m.s_mm), m.pull_input))
    ref = ((md(tips) - torch.from_numpy(y)) ** 2).mean()
    ref.backward()
    want = torch.cat([getattr(md, name).grad.reshape(-1) for name, _ in md.layout]).numpy()
    assert loss == pytest.approx(ref.item(), rel=1e-6)  # k: the model's cubic, not numpy's
    np.testing.assert_allclose(g, want, rtol=1e-5, atol=1e-7 * np.abs(want).max())


def test_refinement_converges_far_past_ftrl_and_repeats_to_the_bit(pool) -> None:
    m, w, X, k, y = pool
    g = np.empty_like(w)
    before = ccminn_sq_grad(w, m.hidden, X, k, y, float(m.s_mm), g)
    runs = []
    for _ in range(2):
        wr = w.copy()
        done = refine_lbfgs(wr, m.hidden, X, k, y, float(m.s_mm), 300, 20)
        runs.append(wr)
    assert done == 300
    np.testing.assert_array_equal(runs[0], runs[1])  # no clock, no randomness
    after = ccminn_sq_grad(runs[0], m.hidden, X, k, y, float(m.s_mm), g)
    params = FtrlParams(alpha=1e-3, beta=0.0, initial_accumulator_value=1e-8)
    wf, _, _, _, _ = _fit(pool, params, 300, 0.9, 300)  # as many FTRL steps, for comparison
    ftrl = ccminn_sq_grad(wf, m.hidden, X, k, y, float(m.s_mm), g)
    assert after < 0.1 * before
    assert after < 0.2 * ftrl


def test_trainer_refines_the_candidate(rig, pretrained) -> None:
    tips, lengths = distorted_cc_pool(100)
    plain = Trainer(_full_batch_spec(rig), pretrained)
    refined = Trainer(_full_batch_spec(rig, refine_iterations=300), pretrained)
    a, b = plain.update(tips, lengths), refined.update(tips, lengths)
    assert a.accepted and b.accepted and a.steps == b.steps == 40
    assert b.loss_after < 0.5 * a.loss_after  # MAPE on the pool, the paper's loss
    # FTRL continues from the refined weights
    np.testing.assert_allclose(refined.ftrl.weights, refined.weights, atol=1e-6)
    assert TrainerSpec.from_rig(rig).refine_iterations == rig.learning.refine_iterations > 0


def test_a_pool_far_off_is_left_to_ftrl(rig, pretrained) -> None:
    tips, lengths = distorted_cc_pool(100)
    probe = Trainer(_full_batch_spec(rig, refine_iterations=50), pretrained).update(tips, lengths)
    far = probe.pool_tip_error_mm
    assert far > 0 and probe.refined == 50
    for below, refined in ((0.5 * far, 0), (2.0 * far, 50)):
        tr = Trainer(_full_batch_spec(rig, refine_iterations=50, refine_below_mm=below),
                     pretrained)
        res = tr.update(tips, lengths)
        assert res.accepted and res.refined == refined
        assert res.pool_tip_error_mm == pytest.approx(far)


def test_a_refinement_out_of_travel_on_the_path_is_not_taken(rig, pretrained,
                                                            monkeypatch) -> None:
    """A refined candidate whose outputs on the desired path leave the modules' travel is
    replaced by FTRL's candidate (``TrainerSpec.path_xy``): a close fit of a far pool can
    extrapolate out of range on the path it will be applied on. When FTRL's leaves it too,
    the update is refused and the weights kept."""
    tips, lengths = distorted_cc_pool(100)
    near = tuple((float(x), float(y)) for x, y in tips[:10, :2])
    # far outside the workspace the outputs are beyond the travel
    far = ((190.0, 0.0), (0.0, 190.0), (-190.0, 0.0), (0.0, -190.0))
    assert Trainer(_full_batch_spec(rig, path_xy=near), pretrained)._travel_where_driven(
        None) == ""
    assert "on the desired path" in Trainer(_full_batch_spec(rig, path_xy=far),
                                            pretrained)._travel_where_driven(None)
    kept = Trainer(_full_batch_spec(rig, refine_iterations=50, path_xy=near), pretrained)
    res_kept = kept.update(tips, lengths)
    assert res_kept.refined == 50 and not res_kept.refine_refused
    plain_tr = Trainer(_full_batch_spec(rig), pretrained)
    plain = plain_tr.update(tips, lengths)
    out = Trainer(_full_batch_spec(rig, refine_iterations=50, path_xy=far), pretrained)
    verdicts = iter(["outputs outside the tendon limits (the check's verdict)", ""])
    monkeypatch.setattr(out, "_travel_where_driven", lambda region: next(verdicts))
    res = out.update(tips, lengths)  # the refined candidate out, FTRL's in
    assert res.refine_refused and res.refined == 0 and res.accepted == plain.accepted
    np.testing.assert_array_equal(out.weights, plain_tr.weights)  # FTRL's candidate
    # the real check: travel +-10 mm, which both candidates keep on the pool (up to 7 mm) and
    # leave on the far path (19-25 mm)
    both = Trainer(_full_batch_spec(rig, refine_iterations=50, path_xy=far, **TIGHT), pretrained)
    res = both.update(tips, lengths)
    assert res.refine_refused and not res.accepted
    assert "outside the tendon limits" in res.reason and "on the desired path" in res.reason
    np.testing.assert_array_equal(both.weights, pretrained)


def test_a_streams_candidate_is_checked_where_its_targets_were(rig, pretrained) -> None:
    """Without a path (a stream) the candidate must keep the travel over the pool's tips and
    the targets sent meanwhile (``tip_region``): early on the tip misses them by centimetres,
    and the next targets lie where the tip has not been."""
    tips, lengths = distorted_cc_pool(100)  # within 60 mm of the axis: up to 5 mm of travel
    assert Trainer(_full_batch_spec(rig, **TIGHT), pretrained).update(tips, lengths).accepted
    sent = np.array(tips[:, :2], dtype=np.float64)
    sent[:4] = ((190.0, 0.0), (0.0, 190.0), (-190.0, 0.0), (0.0, -190.0))  # 19 mm there
    tr = Trainer(_full_batch_spec(rig, **TIGHT), pretrained)
    res = tr.update(tips, lengths, sent)
    assert not res.accepted
    assert "outside the tendon limits" in res.reason and "stream's tips and targets" in res.reason
    np.testing.assert_array_equal(tr.weights, pretrained)
    with pytest.raises(ValueError, match="sent targets"):
        tr.update(tips, lengths, sent[:5])


def test_the_region_of_a_stream_is_the_hull_of_its_points() -> None:
    pts = np.array([[-40.0, -30.0], [40.0, -30.0], [0.0, 30.0]])  # a triangle
    region = tip_region(pts, n=11)
    assert len(region) > 3 * 11  # the points and a grid inside
    inside = region[3:]
    # every grid point lies in the triangle: below both slanted sides, above the base
    assert np.all(inside[:, 1] >= -30.0 - 1e-9)
    assert np.all(inside[:, 1] <= 30.0 - 1.5 * np.abs(inside[:, 0]) + 1e-6)
    assert len(tip_region(np.array([[0.0, 0.0], [10.0, 10.0], [20.0, 20.0]]))) == 3  # a line
    assert len(tip_region(np.array([[1.0, 2.0]]))) == 1


def test_bad_update_settings_are_named(rig) -> None:
    with pytest.raises(ValueError, match="refine_iterations"):
        TrainerSpec.from_rig(rig, refine_iterations=-1)
    with pytest.raises(ValueError, match="refine_below_mm"):
        TrainerSpec.from_rig(rig, refine_below_mm=float("nan"))
    with pytest.raises(ValueError, match="momentum"):
        TrainerSpec.from_rig(rig, momentum=1.0)
    with pytest.raises(ValueError, match="average_share"):
        TrainerSpec.from_rig(rig, average_share=1.5)
