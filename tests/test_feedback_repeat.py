"""The repeating-error memory (iterative learning) of the closed-loop corrector.

``RepeatMemory`` alone: what a loop of mapped error teaches the next loop, the lead, the
smoothing, the bound, pauses. ``FeedbackCorrector`` with it, on a linear plant with a delay and
a disturbance that repeats every loop and jumps at a "corner": feedback alone leaves an error
after each jump; with the memory the later loops' error there shrinks, within the same rate and
authority limits, and the tracker-loss fallback still ends at pure feed-forward.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from controller.loop.feedback import FeedbackCorrector, FeedbackError
from controller.loop.repeat_memory import RepeatMemory, RepeatMemoryError
from controller.rig_config import FeedbackConfig
from tests.test_feedback import DT, RATE_HZ, ConstantJacobian, J, S
from tests.tick_alloc import TICK_ALLOC_SLACK_BYTES, tick_alloc_bytes

PERIOD_S = 2.0


def _teach(mem: RepeatMemory, v, loops: int = 1, t0: float = 0.0) -> None:
    """Run ``loops`` loops from ``t0``, recording value v(t) (pair 0; pair 1 gets -v)."""
    for k in range(round(loops * mem.period_s / DT)):
        t = t0 + k * DT
        mem.advance(t)
        x = v(t % mem.period_s)
        mem.learn(t, x, -x)


def test_what_a_loop_records_is_played_from_the_next_loop_on():
    mem = RepeatMemory(PERIOD_S, 40, 0.0, 0.25, 2.0)
    _teach(mem, lambda t: 0.4)
    # every bin but the last two (learned when the next loop's bins come in) has learned,
    # but nothing plays before the next loop starts
    assert mem.updates == 38 and mem.loops == 0
    assert mem.value(1.0, 0) == 0.0
    assert mem.advance(PERIOD_S) and mem.loops == 1
    assert not mem.advance(PERIOD_S + DT)
    for t in np.arange(0.1, 1.85, 0.05):
        assert mem.value(float(t), 0) == pytest.approx(0.4)
        assert mem.value(float(t), 1) == pytest.approx(-0.4)
    _teach(mem, lambda t: 0.4, t0=PERIOD_S)
    mem.advance(2 * PERIOD_S)
    assert mem.value(1.0, 0) == pytest.approx(0.8)  # played + recorded


def test_the_lead_moves_the_learned_correction_earlier_and_the_bound_holds():
    mem = RepeatMemory(PERIOD_S, 40, 0.2, 0.0, 0.3)  # 50 ms bins
    # seen only in [1.0, 1.05) s: caused 0.2 s before, in [0.8, 0.85)
    _teach(mem, lambda t: 1.0 if 1.0 <= t < 1.05 else 0.0)
    mem.advance(PERIOD_S)
    assert mem.value(0.825, 0) == pytest.approx(0.3)  # learned there, bounded to 0.3 mm
    assert mem.value(1.025, 0) == 0.0
    assert mem.value(0.5, 0) == 0.0 and mem.value(1.5, 1) == 0.0


def test_smoothing_spreads_a_spike_to_the_neighbours():
    mem = RepeatMemory(PERIOD_S, 40, 0.0, 0.25, 5.0)
    _teach(mem, lambda t: 1.0 if 1.0 <= t < 1.05 else 0.0)  # bin 20 only
    mem.advance(PERIOD_S)
    centre = (20 + 0.5) * mem.bin_s
    assert mem.value(centre, 0) == pytest.approx(0.5)
    assert mem.value(centre - mem.bin_s, 0) == pytest.approx(0.25)
    assert mem.value(centre + mem.bin_s, 0) == pytest.approx(0.25)
    assert mem.value(centre + 0.5 * mem.bin_s, 0) == pytest.approx(0.375)  # linear between


def test_nothing_before_the_start_and_a_pause_drops_the_open_bin():
    mem = RepeatMemory(PERIOD_S, 40, 0.1, 0.0, 5.0)
    for k in range(round(0.1 / DT) - 1):  # caused before t = 0: not learned
        mem.learn(k * DT, 1.0, 1.0)
    assert mem.updates == 0 and mem._bin == -1
    mem.reset()
    paused = False
    for k in range(round(1.0 / DT)):
        t = 0.1 + k * DT
        mem.advance(t)
        if not paused and t >= 0.36:  # the tracker is lost in bin 5 (t - lead in [0.25, 0.3))
            mem.pause()  # what bin 5 had before the gap is dropped, not mixed in
            paused = True
        v = 1.0 if t < 0.36 else 3.0
        mem.learn(t, v, v)
    mem.advance(PERIOD_S)
    assert mem.value(2.5 * mem.bin_s, 0) == pytest.approx(1.0)
    assert mem.value(5.5 * mem.bin_s, 0) == pytest.approx(3.0)  # only after the gap
    assert mem.value(7.5 * mem.bin_s, 1) == pytest.approx(3.0)


def test_bad_arguments_are_refused_by_name():
    for kw, match in (({"period_s": 0.0}, "period_s"), ({"bins": 2}, "bins"),
                      ({"lead_s": -0.1}, "lead_s"), ({"smooth": 0.5}, "smooth"),
                      ({"limit_mm": math.nan}, "limit_mm")):
        args = {"period_s": 2.0, "bins": 10, "lead_s": 0.05, "smooth": 0.2, "limit_mm": 2.0} | kw
        with pytest.raises(RepeatMemoryError, match=match):
            RepeatMemory(**args)
    c = FeedbackCorrector(ConstantJacobian(), FeedbackConfig(), RATE_HZ)
    with pytest.raises(FeedbackError, match="repeat_every"):
        c.repeat_every(-1.0)


# ---------------------------------------------------------------------- with the corrector

DELAY_TICKS = 12  # the plant answers the command 48 ms later (tracker, filter, drives)


def _disturbance(t: float) -> np.ndarray:
    """The feed-forward's miss (mm), repeating every loop: it jumps at t = 0.6 and 1.4 s."""
    ph = t % PERIOD_S
    return np.array([-1.5, 1.0]) if 0.6 <= ph < 1.4 else np.array([1.0, 0.5])


def _closed_loop(loops: int, repeat: bool, monkeypatch, error_gain: float = 0.3,
                 **cfg) -> tuple[list, list, object]:
    """Mean |error| per loop in the 0.3 s after each jump; the corrections; the corrector."""
    cfg = {"repeat": repeat, "repeat_error_gain": error_gain, "repeat_lead_s": 0.05,
           "repeat_bins": 200, "repeat_smooth": 0.25, **cfg}
    c = FeedbackCorrector(ConstantJacobian(), dataclasses.replace(FeedbackConfig(), **cfg),
                          RATE_HZ, 60.0, 0.017)
    c.repeat_every(PERIOD_S)
    lengths = np.full(4, S)
    desired = np.zeros(2)
    pending = [np.zeros(4)] * DELAY_TICKS
    corner_err: list[list[float]] = [[] for _ in range(loops)]
    dls = []
    for k in range(round(loops * PERIOD_S * RATE_HZ)):
        t = k * DT
        tip = _disturbance(t) + J[:2] @ pending[0]
        dl = c.step(desired, tip, 0.02, lengths, t_s=t).copy()
        dls.append(dl)
        pending = [*pending[1:], dl]
        ph = t % PERIOD_S
        if 0.6 <= ph < 0.9 or 1.4 <= ph < 1.7:
            corner_err[int(t // PERIOD_S)].append(float(np.hypot(*tip)))
    return [float(np.mean(e)) for e in corner_err], dls, c


@pytest.mark.learned
def test_the_memory_removes_the_repeating_error_feedback_leaves(monkeypatch):
    cfg = {"gain_per_s": 8.0, "max_correction_mm": 2.0, "max_rate_mm_s": 3.0}
    fb_only, _, c0 = _closed_loop(4, False, monkeypatch, **cfg)
    ilc, dls, c = _closed_loop(4, True, monkeypatch, **cfg)
    assert c0.memory is None and c0.counts["repeat_updates"] == 0
    # loop 1 has nothing learned yet: the same as feedback alone
    assert ilc[0] == pytest.approx(fb_only[0], rel=1e-9)
    # feedback alone repeats its error after every jump; the memory takes most of it away
    assert fb_only[3] == pytest.approx(fb_only[1], rel=0.05)
    assert ilc[1] < 0.7 * fb_only[1] and ilc[3] < 0.4 * fb_only[3], (fb_only, ilc)
    assert c.counts["repeat_updates"] > 0
    # the memory stays inside the corrector's rate and authority limits; pairs antagonistic
    dl = np.array(dls)
    assert np.abs(dl).max() <= 2.0 + 1e-12
    assert np.abs(np.diff(dl, axis=0)).max() <= 3.0 * DT + 1e-12
    np.testing.assert_allclose(dl[:, 2:], -dl[:, :2])


def test_without_trajectory_time_or_after_tracker_loss_it_is_feedback_as_before(monkeypatch):
    cfg = {"gain_per_s": 8.0, "max_rate_mm_s": 3.0}
    _, _, c = _closed_loop(3, True, monkeypatch, **cfg)
    assert c.memory is not None and c.memory.value(0.7, 0) != 0.0
    # no trajectory time (the approach): the memory is neither played nor taught
    ref = FeedbackCorrector(ConstantJacobian(), dataclasses.replace(FeedbackConfig(), **cfg),
                            RATE_HZ, 60.0, 0.017)
    c.reset()
    c.memory._play[0][:] = [0.7] * c.memory.bins  # something learned (reset forgot the rest)
    lengths = np.full(4, S)
    for _ in range(30):
        a = c.step(np.zeros(2), np.array([-1.0, 0.5]), 0.02, lengths)
        b = ref.step(np.zeros(2), np.array([-1.0, 0.5]), 0.02, lengths)
        np.testing.assert_array_equal(a, b)
    # tracker lost: the correction, memory included, decays to zero (pure feed-forward)
    for k in range(200):
        c.step(np.zeros(2), np.zeros(2), 0.02, lengths, t_s=1.0 + k * DT)
    assert abs(c.correction_mm[0]) > 0.3
    for k in range(2000):
        c.step(np.zeros(2), np.zeros(2), math.inf, lengths, t_s=2.0 + k * DT)
    np.testing.assert_array_equal(c.correction_mm, np.zeros(4))


def test_no_allocation_per_tick_with_the_memory(monkeypatch):
    c = FeedbackCorrector(ConstantJacobian(), FeedbackConfig(repeat=True), RATE_HZ, 60.0,
                          0.017)
    c.repeat_every(PERIOD_S)
    lengths = np.full(4, S)
    desired = np.array([10.0, 5.0])
    tip = np.array([9.0, 5.5, 190.0])
    clock = [0.0]

    def tick() -> None:
        clock[0] += DT
        c.step(desired, tip, 0.02, lengths, t_s=clock[0])

    growth, peak = tick_alloc_bytes(tick, n=2000)
    assert growth <= TICK_ALLOC_SLACK_BYTES and peak <= TICK_ALLOC_SLACK_BYTES, (growth, peak)
    assert c.counts["repeat_updates"] > 0
