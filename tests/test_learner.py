"""The learner process end to end: feeding pools, adopting versions, death and restart."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable

import numpy as np
import pytest
import torch

from benchmarks.learner import ALPHA, distorted_cc_pool, pretrained_weights
from controller.learning.ftrl import FtrlParams
from controller.learning.learner import LearnerHandle, LearnerOptions
from controller.learning.online_training import TrainerSpec, antagonist_targets, mape
from controller.model_names import DEFAULT_INVERSE_MODEL
from controller.models import make_inverse_model


def wait_for(cond: Callable[[], bool], timeout_s: float = 30.0, what: str = "condition") -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


@pytest.fixture(scope="module")
def setup(rig):
    w0 = pretrained_weights(rig)
    live = make_inverse_model(DEFAULT_INVERSE_MODEL, rig.robot.length_mm,
                              rig.robot.tendon_radius_mm, seed=1)
    live.set_flat(w0)
    spec = TrainerSpec.from_rig(rig, ftrl=FtrlParams.from_config(rig.learning, alpha=ALPHA))
    handle = LearnerHandle(spec, w0, LearnerOptions(pool_capacity=100))
    handle.start()
    yield handle, live
    handle.close()


def pool_loss(model, tips, lengths) -> float:
    with torch.no_grad():
        return float(mape(model(torch.from_numpy(tips)), torch.from_numpy(lengths)))


def submit_and_adopt(handle: LearnerHandle, live, *pool) -> int | None:
    """Submit one pool, wait until the learner has handled it, adopt what it published."""
    goal = handle.finished() + 1
    handle.submit(*pool)
    assert handle.wait_finished(goal, 60.0), handle.stats()
    into = live.flat.detach().numpy()
    return handle.poll_new_weights(into)


@pytest.mark.learned
def test_pools_reduce_the_loss_and_versions_arrive(setup) -> None:
    handle, live = setup
    tips, lengths = distorted_cc_pool(100)
    before = pool_loss(live, tips, lengths)
    versions = []
    for j in range(4):
        t, l = distorted_cc_pool(100, phase=0.02 * j)
        v = submit_and_adopt(handle, live, t, l)
        assert v is not None, handle.stats()
        versions.append(v)
    assert versions == sorted(versions) and len(set(versions)) == 4
    after = pool_loss(live, tips, lengths)
    assert after < 0.6 * before
    st = handle.stats()
    assert st["published"] == 4 and st["rejected"] == 0
    assert st["last_loss_after"] < st["last_loss_before"]
    assert handle.version == versions[-1]
    np.testing.assert_array_equal(handle.last_good, live.get_flat())


def test_nan_candidate_is_refused_in_the_process(setup) -> None:
    handle, live = setup
    w_before = live.get_flat()
    tips, lengths = distorted_cc_pool(100)
    lengths[3, 0] = 0.0  # eq. (10) divides by it: the candidate goes NaN
    rejected = handle.stats()["rejected_nonfinite"]
    assert submit_and_adopt(handle, live, np.c_[tips, lengths]) is None  # the (n, 6) form
    assert handle.stats()["rejected_nonfinite"] == rejected + 1
    np.testing.assert_array_equal(live.get_flat(), w_before)
    assert handle.is_alive()
    bad = np.full((100, 4), np.nan, dtype=np.float32)  # a non-finite pool is not even trained
    n_bad = handle.stats()["bad_pools"]
    handle.submit(tips, bad)
    wait_for(lambda: handle.stats()["bad_pools"] == n_bad + 1, what="bad pool counted")
    # a bad pool is finished with too; nothing more is coming
    assert handle.finished() == sum(handle.stats()[k] for k in ("updates", "bad_pools", "errors"))
    assert not handle.wait_finished(handle.finished() + 1, 0.05)


def test_a_pools_sent_targets_reach_the_learners_travel_check(rig) -> None:
    """A stream's pool (no path): the targets sent beside the pairs go to the learner, which
    refuses a candidate that would leave the travel there (here +-10 mm, where the pool's own
    tips need up to 5 mm and targets 190 mm off the axis about 19 mm)."""
    import dataclasses

    w0 = pretrained_weights(rig)
    spec = dataclasses.replace(
        TrainerSpec.from_rig(rig, ftrl=FtrlParams.from_config(rig.learning, alpha=ALPHA)),
        tendon_min_mm=-10.0, tendon_max_mm=10.0)
    handle = LearnerHandle(spec, w0, LearnerOptions(pool_capacity=100))
    handle.start()
    try:
        live = make_inverse_model(DEFAULT_INVERSE_MODEL, rig.robot.length_mm,
                                  rig.robot.tendon_radius_mm)
        live.set_flat(w0)
        tips, lengths = distorted_cc_pool(100)
        sent = np.array(tips[:, :2])
        sent[:4] = ((190.0, 0.0), (0.0, 190.0), (-190.0, 0.0), (0.0, -190.0))
        assert submit_and_adopt(handle, live, tips, lengths, sent) is None
        st = handle.stats()
        assert st["rejected_limits"] == 1 and st["published"] == 0
        assert submit_and_adopt(handle, live, tips, lengths) is not None  # its tips alone: in
        with pytest.raises(ValueError, match="and targets"):
            handle.submit(tips, lengths, sent[:, :1])
    finally:
        handle.close()


def test_killed_learner_is_detected_and_restarted_from_last_good(setup) -> None:
    handle, live = setup
    last_version = handle.version
    last_good = handle.last_good
    old_pid = handle.pid
    os.kill(old_pid, signal.SIGKILL)
    wait_for(lambda: not handle.is_alive(), what="the death to be seen")
    assert handle.deaths == 1 and handle.last_exitcode == -signal.SIGKILL
    age = handle.heartbeat_age_s()
    wait_for(lambda: handle.heartbeat_age_s() > age + 0.05, what="the heartbeat to age")
    handle.restart()
    assert handle.is_alive() and handle.pid != old_pid
    tips, lengths = distorted_cc_pool(100, phase=0.3)
    # the live model holds last_good; the learner's loss is on its training targets
    targets = antagonist_targets(lengths, handle.spec.s_mm).astype(np.float32)
    expected_before = pool_loss(live, tips, targets)
    v = submit_and_adopt(handle, live, tips, lengths)
    assert v is not None and v > last_version
    st = handle.stats()
    # the new learner started from the last good weights, not from the initial ones
    assert st["last_loss_before"] == pytest.approx(expected_before, rel=1e-4)
    assert not np.array_equal(live.get_flat(), last_good)
    assert handle.deaths == 1  # a planned restart is not a death


def test_accumulator_reset_request_reaches_the_learner(setup) -> None:
    handle, _ = setup
    before = handle.stats()["accum_resets"]
    handle.request_reset()
    wait_for(lambda: handle.stats()["accum_resets"] == before + 1, what="the reset")


def test_submit_refuses_bad_pools(setup) -> None:
    handle, _ = setup
    with pytest.raises(ValueError, match="pool needs tips"):
        handle.submit(np.zeros((101, 2), np.float32), np.zeros((101, 4), np.float32))
    with pytest.raises(ValueError, match="pool needs tips"):
        handle.submit(np.zeros((10, 2), np.float32), np.zeros((10, 3), np.float32))
    with pytest.raises(ValueError, match=r"rows \[x, y, l1, l2, l3, l4\]"):
        handle.submit(np.zeros((10, 5), np.float32))
    with pytest.raises(ValueError, match="initial_weights"):
        LearnerHandle(handle.spec, np.zeros(720))
