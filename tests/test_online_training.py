"""One online update: numpy CCMINN gradient, FTRL training on a pool, candidate validation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from benchmarks.learner import ALPHA, distorted_cc_pool, pretrained_weights
from controller.learning.ccminn_grad import CCMINNGrad
from controller.learning.ftrl import FtrlParams
from controller.learning.online_training import Trainer, TrainerSpec, mape, validate_candidate
from controller.models import make_inverse_model

pytestmark = pytest.mark.learned  # rerun on another CPU's code paths: tests/test_cpu_paths.py


@pytest.fixture(scope="module")
def pretrained(rig) -> np.ndarray:
    """CCMINN after the paper's pretraining: one epoch on 100 constant-curvature pairs."""
    return pretrained_weights(rig)


@pytest.fixture
def spec(rig) -> TrainerSpec:
    """FTRL alone (the refinement after it is tested in test_ccminn_fit)."""
    return TrainerSpec.from_rig(rig, ftrl=FtrlParams.from_config(rig.learning, alpha=ALPHA),
                                refine_iterations=0)


def test_numpy_gradient_matches_autograd(rig) -> None:
    m = make_inverse_model("ccminn", rig.robot.length_mm, rig.robot.tendon_radius_mm, seed=5)
    tips, lengths = distorted_cc_pool(12, diameter_mm=150.0)
    fast = CCMINNGrad(m, m.flat.detach().numpy())
    X, k = fast.inputs(tips)
    loss = fast.loss_and_grad(X, k, lengths.astype(np.float64))
    m.zero_grad()
    ref = mape(m(torch.from_numpy(tips)), torch.from_numpy(lengths))
    ref.backward()
    assert loss == pytest.approx(float(ref.detach()), rel=1e-5)
    g = m.grad_vector()
    np.testing.assert_allclose(fast.grad, g, rtol=1e-4, atol=1e-5 * np.abs(g).max())


def test_update_reduces_pool_loss_and_keeps_going(spec: TrainerSpec, pretrained) -> None:
    tr = Trainer(spec, pretrained)
    first = None
    for j in range(4):
        tips, lengths = distorted_cc_pool(100, phase=0.02 * j)
        res = tr.update(tips, lengths)
        assert res.accepted, res.reason
        assert res.loss_after < res.loss_before
        assert res.steps == spec.epochs_per_update * 100 // spec.batch_size
        first = first if first is not None else res.loss_before
    assert res.loss_after < 0.6 * first
    assert tr.fast_path_failures == 0


def test_numpy_and_autograd_paths_give_the_same_update(spec: TrainerSpec, pretrained) -> None:
    tips, lengths = distorted_cc_pool(40)
    fast, slow = Trainer(spec, pretrained), Trainer(spec, pretrained)
    slow._fast = None  # force the generic autograd path
    a, b = fast.update(tips, lengths), slow.update(tips, lengths)
    assert a.accepted and b.accepted
    assert a.loss_after == pytest.approx(b.loss_after, rel=2e-3)
    # float64 against float32 over 500 sign-gradient (MAPE) steps: a weight moves ~0.1-0.5,
    # the two paths part by up to ~3e-4 in a few of the 720
    np.testing.assert_allclose(fast.weights, slow.weights, atol=1e-3)


def test_the_pull_input_trains_on_the_compiled_path_as_with_autograd(rig) -> None:
    """CCMINN with the pull input (ccminn-pull): the learner's compiled path computes its
    inputs as the model does (no fallback), and agrees with the autograd path."""
    from calibration.train import pretrain_cc

    torch.manual_seed(0)
    m = make_inverse_model("ccminn-pull", rig.robot.length_mm, rig.robot.tendon_radius_mm)
    pretrain_cc(m, rig)
    spec = TrainerSpec.from_rig(rig, model_name="ccminn-pull", refine_iterations=0,
                                ftrl=FtrlParams.from_config(rig.learning, alpha=ALPHA))
    tips, lengths = distorted_cc_pool(40)
    fast, slow = Trainer(spec, m.get_flat()), Trainer(spec, m.get_flat())
    assert fast.model.pull_input and fast._fast is not None and fast._fast.pull_input
    slow._fast = None
    a, b = fast.update(tips, lengths), slow.update(tips, lengths)
    assert a.accepted and b.accepted and a.loss_after < a.loss_before
    assert fast.fast_path_failures == 0
    np.testing.assert_allclose(fast.weights, slow.weights, atol=1e-3)


def test_validation_refuses_bad_candidates(spec: TrainerSpec) -> None:
    w = np.zeros(10, dtype=np.float32)
    good = np.full((5, 4), spec.s_mm)
    assert validate_candidate(w, good, 1.0, 0.9, spec) == ""
    assert "non-finite weights" in validate_candidate(np.r_[w, np.nan], good, 1.0, 0.9, spec)
    bad = good.copy()
    bad[2, 1] = np.inf
    assert "non-finite outputs" in validate_candidate(w, bad, 1.0, 0.9, spec)
    out = good.copy()
    out[0, 0] = spec.s_mm - spec.tendon_max_mm - 2 * spec.limit_margin_mm - 0.1  # pulled too far
    assert "tendon limits" in validate_candidate(w, out, 1.0, 0.9, spec)
    assert "pool loss rose" in validate_candidate(w, good, 1.0, 1.1, spec)


def test_nan_candidate_is_refused_and_weights_kept(spec: TrainerSpec, pretrained) -> None:
    tr = Trainer(spec, pretrained)
    tips, lengths = distorted_cc_pool(100)
    lengths[7, 2] = 0.0  # a zero target makes eq. (10) infinite: the steps turn NaN
    res = tr.update(tips, lengths)
    assert not res.accepted and "non-finite" in res.reason
    np.testing.assert_array_equal(tr.weights, pretrained)
    good = tr.update(*distorted_cc_pool(100))  # the trainer recovered (accumulator reset)
    assert good.accepted and good.loss_after < good.loss_before


def test_worse_candidate_is_rolled_back(rig, pretrained) -> None:
    # far too large a step, and the last iterate as the candidate: the loss explodes (or the
    # weights overflow on the way)
    hot = TrainerSpec.from_rig(rig, ftrl=FtrlParams(alpha=10.0), average_share=0.0, momentum=0.0,
                               batch_size=10, epochs_per_update=50)
    tr = Trainer(hot, pretrained)
    res = tr.update(*distorted_cc_pool(100))
    assert not res.accepted
    assert any(r in res.reason for r in ("pool loss rose", "tendon limits", "non-finite"))
    np.testing.assert_array_equal(tr.weights, pretrained)
    assert tr.ftrl.step(np.zeros(tr.ftrl.n)) == pytest.approx(pretrained, abs=1e-6)


def test_bad_pool_and_spec_are_named(spec: TrainerSpec, pretrained) -> None:
    tr = Trainer(spec, pretrained)
    with pytest.raises(ValueError, match="pool needs tips"):
        tr.update(np.zeros((5, 2)), np.zeros((4, 4)))
    with pytest.raises(ValueError, match="batch_size"):
        TrainerSpec("ccminn", 200.0, 8.0, -20.0, 20.0, batch_size=0)
    with pytest.raises(ValueError, match="tendon limits"):
        TrainerSpec("ccminn", 200.0, 8.0, 20.0, -20.0)


def test_replayed_pools_are_trained_again_with_the_new_one(spec: TrainerSpec, pretrained,
                                                            ) -> None:
    """``replay_pools``: an update of an open path's pool trains the last ones too, as one
    full batch; dropping the replay (reset_accumulator: the plant changed) trains it alone."""
    import dataclasses

    tr = Trainer(dataclasses.replace(spec, replay_pools=1), pretrained)
    a_tips, a_len = distorted_cc_pool(100, diameter_mm=80.0)
    b_tips, b_len = distorted_cc_pool(100, diameter_mm=140.0, phase=0.3)
    assert tr.update(a_tips, a_len).accepted
    before = tr.loss(torch.from_numpy(np.vstack([a_tips, b_tips])),
                     torch.from_numpy(tr.targets(np.vstack([a_len, b_len])).astype(np.float32)))
    res = tr.update(b_tips, b_len)
    assert res.loss_before == pytest.approx(before[0], rel=1e-6)  # on both pools
    # one full batch of both: as many steps as one pool alone takes
    assert res.steps == spec.epochs_per_update * 100 // spec.batch_size
    tr.reset_accumulator()  # forgets the replay: the next update is of its pool alone
    res = tr.update(a_tips, a_len)
    tr2 = Trainer(spec, tr.weights)
    assert res.loss_after == pytest.approx(tr2.loss(
        torch.from_numpy(a_tips), torch.from_numpy(tr2.targets(a_len).astype(np.float32)))[0],
        rel=1e-6)
