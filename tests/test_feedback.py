"""FeedbackCorrector: convergence, rate and authority limits, antagonistic pairs, freeze and
decay on tracker loss, anti-windup, no allocation per tick.

The forward model is a stand-in with a constant Jacobian (the corrector is the unit under
test); the plant is the linear map tip = tip0 + J dl it assumes, with a model error offset.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from controller.kinematics import tip_from_cable_lengths
from controller.loop.feedback import FeedbackCorrector, FeedbackError
from controller.rig_config import FeedbackConfig
from tests.tick_alloc import TICK_ALLOC_SLACK_BYTES, tick_alloc_bytes

RATE_HZ = 250.0
DT = 1.0 / RATE_HZ
S = 200.0
# d tip / d l at the straight pose of a CC robot with s / (4 D) = 6.25: tendon 1 pulled in
# (l_1 shorter) bends towards +x, tendon 3 the other way
J = np.array([[-6.25, 0.0, 6.25, 0.0],
              [0.0, -6.25, 0.0, 6.25],
              [0.0, 0.0, 0.0, 0.0]])


class ConstantJacobian:
    """A forward model whose Jacobian is J everywhere (counts its calls)."""

    def __init__(self, jac: np.ndarray = J) -> None:
        self.jac = jac
        self.calls = 0

    def jacobian(self, lengths_mm: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        self.calls += 1
        if out is None:
            return self.jac.copy()
        out[:] = self.jac
        return out


def _corrector(**cfg) -> tuple[FeedbackCorrector, ConstantJacobian]:
    fkm = ConstantJacobian()
    c = FeedbackCorrector(fkm, dataclasses.replace(FeedbackConfig(), **cfg), RATE_HZ, 60.0,
                          0.017)
    return c, fkm


def _run(c: FeedbackCorrector, desired: np.ndarray, tip0: np.ndarray, ticks: int,
         age_s: float = 0.02) -> list[np.ndarray]:
    """Close the loop on the linear plant tip = tip0 + J dl; the corrections per tick."""
    lengths = np.full(4, S)
    tip = tip0.copy()
    out = []
    for _ in range(ticks):
        dl = c.step(desired, tip, age_s, lengths)
        out.append(dl.copy())
        tip = tip0 + J[:2] @ dl
    return out


@pytest.mark.learned
def test_error_decays_at_the_gain_and_pairs_stay_antagonistic():
    c, fkm = _corrector(gain_per_s=8.0, max_correction_mm=5.0, max_rate_mm_s=50.0,
                        damping=0.5, jacobian_every_n_ticks=10)
    desired = np.array([40.0, -10.0])
    tip0 = desired + np.array([-3.0, 2.0])  # the feed-forward misses by 3.6 mm
    dl = _run(c, desired, tip0, round(0.5 * RATE_HZ))
    err = [np.linalg.norm(tip0 + J[:2] @ d - desired) for d in dl]
    e0 = math.hypot(3.0, 2.0)
    # after 0.25 s at 8 /s, exp(-2) of the error is left (damping slows it by < 1 %)
    assert err[round(0.25 * RATE_HZ) - 1] == pytest.approx(e0 * math.exp(-2.0), rel=0.05)
    assert err[-1] < 0.05 * e0
    last = dl[-1]
    np.testing.assert_allclose(last[2:], -last[:2])  # tendon i + 2 mirrors tendon i
    # pulling tendon 1 in (dl_1 < 0) moves the tip towards +x, where the error points
    assert last[0] < 0 and last[1] > 0
    assert fkm.calls == math.ceil(len(dl) / 10)  # recomputed every 10 ticks
    assert c.counts["integrating"] == len(dl)


def test_rate_and_authority_limits():
    c, _ = _corrector(gain_per_s=50.0, max_correction_mm=1.5, max_rate_mm_s=2.0)
    desired = np.array([0.0, 0.0])
    tip0 = np.array([-80.0, 60.0])  # far beyond what 1.5 mm of cable can correct
    dl = np.array(_run(c, desired, tip0, round(2.0 * RATE_HZ)))
    steps = np.abs(np.diff(np.vstack([np.zeros(4), dl]), axis=0))
    assert steps.max() <= 2.0 * DT + 1e-12  # mm per tick at 2 mm/s
    assert steps.max() == pytest.approx(2.0 * DT)  # and the limit was reached
    assert np.abs(dl).max() == pytest.approx(1.5)  # authority reached, never exceeded
    assert np.abs(dl).max() <= 1.5 + 1e-12
    assert c.counts["rate_limited"] > 0 and c.counts["saturated"] > 0


def test_anti_windup_leaves_the_limit_at_once():
    """Saturated for seconds, then the error reverses: the correction moves back on the very
    next tick (an integral that had wound up would stay at the limit for seconds)."""
    c, _ = _corrector(gain_per_s=20.0, max_correction_mm=1.0, max_rate_mm_s=20.0)
    lengths = np.full(4, S)
    far = np.array([-50.0, 0.0])
    for _ in range(round(3.0 * RATE_HZ)):
        c.step(np.zeros(2), far, 0.02, lengths)
    assert c.correction_mm[0] == pytest.approx(-1.0)  # at the limit (pulled in)
    before = c.correction_mm[0]
    c.step(np.zeros(2), -0.1 * far, 0.02, lengths)  # now the tip is past the target
    assert c.correction_mm[0] > before + 1e-3


def test_safety_limited_ticks_are_taken_back():
    c, _ = _corrector(gain_per_s=8.0)
    lengths = np.full(4, S)
    c.step(np.zeros(2), np.array([-2.0, 0.0]), 0.02, lengths)
    kept = c.correction_mm.copy()
    assert np.abs(kept).max() > 0
    for _ in range(50):  # the safety filter clamps every command from now on
        c.step(np.zeros(2), np.array([-2.0, 0.0]), 0.02, lengths)
        c.limited()
    np.testing.assert_array_equal(c.correction_mm, kept)
    assert c.counts["undone"] == 50


def test_tracker_gap_freezes_then_decays_to_feed_forward():
    c, _ = _corrector(gain_per_s=8.0, max_rate_mm_s=1.0, freeze_s=0.2)
    lengths = np.full(4, S)
    for _ in range(100):
        c.step(np.zeros(2), np.array([-3.0, 1.0]), 0.02, lengths)
    held = c.correction_mm.copy()
    assert np.abs(held).max() > 0.1
    # frames stop: older than latency + 2.5 frame periods -> frozen, whatever the error says
    for age in np.arange(0.07, 0.2, DT):
        c.step(np.zeros(2), np.array([-30.0, 30.0]), float(age), lengths)
    np.testing.assert_array_equal(c.correction_mm, held)
    assert c.counts["frozen"] > 0
    # beyond freeze_s: back to zero at the rate limit (1 mm/s), then pure feed-forward
    n = 0
    while np.abs(c.correction_mm).max() > 0:
        before = c.correction_mm.copy()
        c.step(np.zeros(2), np.array([-30.0, 30.0]), 0.3 + n * DT, lengths)
        assert np.abs(c.correction_mm - before).max() <= 1.0 * DT + 1e-12
        n += 1
    assert n == math.ceil(np.abs(held).max() / DT - 1e-9)
    c.step(np.zeros(2), np.zeros(2), math.inf, lengths)  # no frame at all
    c.step(np.zeros(2), np.zeros(2), math.nan, lengths)
    np.testing.assert_array_equal(c.correction_mm, np.zeros(4))


def test_release_decays_and_bad_jacobian_is_not_used():
    c, _ = _corrector(max_rate_mm_s=1.0)
    lengths = np.full(4, S)
    for _ in range(50):
        c.step(np.zeros(2), np.array([-3.0, 0.0]), 0.02, lengths)
    assert c.correction_mm[0] < 0
    for _ in range(1000):
        c.release()
    np.testing.assert_array_equal(c.correction_mm, np.zeros(4))
    # a singular Jacobian without damping: no gain, the correction stays where it is
    bad = FeedbackCorrector(ConstantJacobian(np.zeros((3, 4))),
                            dataclasses.replace(FeedbackConfig(), damping=0.0), RATE_HZ)
    bad.step(np.zeros(2), np.array([-3.0, 0.0]), 0.02, lengths)
    np.testing.assert_array_equal(bad.correction_mm, np.zeros(4))
    assert bad.counts["jacobian_failures"] == 1


@pytest.mark.parametrize("u", [(0.0, 0.0), (14.0, -4.4), (-6.0, 9.0)])
def test_the_fallback_jacobian_is_the_constant_curvature_one(u):
    c = FeedbackCorrector(ConstantJacobian(), FeedbackConfig(), RATE_HZ, 60.0, 0.017, S, 8.0)

    def tip(v):
        lengths = np.array([S + v[0], S + v[1], S - v[0], S - v[1]])
        return tip_from_cable_lengths(lengths[None], S, 8.0)[0][:2]

    v, e = np.array(u), 1e-4
    numeric = np.column_stack([(tip(v + d) - tip(v - d)) / (2 * e)
                               for d in (np.array([e, 0.0]), np.array([0.0, e]))])
    a, b, cc, d = c._cc_pair_jacobian(np.array([S + u[0], S + u[1], S - u[0], S - u[1]]))
    np.testing.assert_allclose([[a, b], [cc, d]], numeric, rtol=1e-5, atol=1e-6)


def test_a_jacobian_the_geometry_contradicts_is_replaced_by_the_drawings():
    """A learned Jacobian with the wrong sign in one pair (where the forward model
    extrapolates) would push the tip away; the corrector takes the CC one of s, D instead."""
    wrong = J.copy()
    wrong[0, 0], wrong[0, 2] = 0.2, -0.2  # d x / d u_1 = +0.4: pulling tendon 1 moves -x
    lengths = np.full(4, S)

    def close(c: FeedbackCorrector) -> float:
        tip = np.array([-3.0, 0.0, 190.0])
        for _ in range(1500):  # the plant is the true J: tip = tip0 + J dl
            dl = c.step(np.zeros(2), tip, 0.02, lengths)
            tip = np.array([-3.0, 0.0, 190.0]) + J @ dl
        return float(np.hypot(*tip[:2]))

    guarded = FeedbackCorrector(ConstantJacobian(wrong), FeedbackConfig(), RATE_HZ, 60.0, 0.017,
                                S, 8.0)
    assert close(guarded) < 0.05  # converged on the 3 mm error
    assert guarded.counts["jacobian_fallbacks"] > 0 and guarded.counts["jacobian_failures"] == 0
    # without the drawing the gain is never set: no correction rather than the wrong one
    bare = FeedbackCorrector(ConstantJacobian(wrong), FeedbackConfig(), RATE_HZ, 60.0, 0.017)
    assert close(bare) == pytest.approx(3.0)
    assert bare.counts["jacobian_failures"] > 0 and bare.counts["jacobian_fallbacks"] == 0


def test_no_allocation_per_tick():
    c, _ = _corrector(jacobian_every_n_ticks=10)
    lengths = np.full(4, S)
    desired = np.array([10.0, 5.0])
    tip = np.array([9.0, 5.5, 190.0])
    growth, peak = tick_alloc_bytes(lambda: c.step(desired, tip, 0.02, lengths), n=2000)
    assert growth <= TICK_ALLOC_SLACK_BYTES and peak <= TICK_ALLOC_SLACK_BYTES, (growth, peak)


def test_bad_arguments_are_refused():
    with pytest.raises(FeedbackError, match="rate_hz"):
        FeedbackCorrector(ConstantJacobian(), FeedbackConfig(), 0.0)
    with pytest.raises(FeedbackError, match="frame_rate_hz"):
        FeedbackCorrector(ConstantJacobian(), FeedbackConfig(), RATE_HZ, math.nan)
    with pytest.raises(FeedbackError, match="no jacobian"):
        FeedbackCorrector(object(), FeedbackConfig(), RATE_HZ)  # type: ignore[arg-type]
    with pytest.raises(FeedbackError, match="give both"):
        FeedbackCorrector(ConstantJacobian(), FeedbackConfig(), RATE_HZ, 60.0, 0.0, S, None)
    with pytest.raises(FeedbackError, match="give both"):
        FeedbackCorrector(ConstantJacobian(), FeedbackConfig(), RATE_HZ, 60.0, 0.0, 8.0, S)


def test_feedback_section_is_range_checked(rig):
    from controller.rig_config import RigConfigError, load_rig

    assert rig.feedback == FeedbackConfig()  # default.toml carries the defaults
    with pytest.raises(RigConfigError, match=r"feedback\.max_correction_mm = -1\.0 is out of "
                                             r"range: allowed in \[0, 20\]"):
        load_rig(overrides={"feedback": {"max_correction_mm": -1.0}})
    with pytest.raises(RigConfigError, match=r"feedback\.in_learning = 'yes': expected true"):
        load_rig(overrides={"feedback": {"in_learning": "yes"}})
    with pytest.raises(RigConfigError, match=r"unknown key feedback\.gain"):
        load_rig(overrides={"feedback": {"gain": 1.0}})
