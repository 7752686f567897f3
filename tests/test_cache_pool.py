"""Data cache pool: recording rules, capacity, snapshots, time alignment with the encoders."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.learning.cache_pool import CachePool, CachePoolError, PositionRing
from controller.learning.monitor import Mode
from controller.loop.tip_filter import FuseResult, TipFilter
from tests.tick_alloc import TICK_ALLOC_SLACK_BYTES, tick_alloc_bytes

DT = 0.004  # 250 Hz ticks


def ramp(t: float) -> np.ndarray:
    """Module positions (mm) moving at a few mm/s, tendons 1/3 and 2/4 antagonistic."""
    return np.array([2.0 + 3.0 * t, -1.0 + 1.5 * t, -2.0 - 3.0 * t, 1.0 - 1.5 * t])


def filled_ring(pool: CachePool, t_end: float, f=ramp) -> None:
    for k in range(int(t_end / DT) + 1):
        pool.push_positions(k * DT, f(k * DT))


def test_records_only_in_learning_mode(rig):
    pool = CachePool.from_rig(rig)
    filled_ring(pool, 0.5)
    tip = np.array([10.0, 5.0, 195.0])
    assert not pool.record(0.4, tip, Mode.APPLICATION)
    assert pool.count == 0 and pool.skipped_mode == 1
    assert pool.record(0.4, tip, Mode.LEARNING)
    assert pool.count == 1


def test_cable_lengths_from_encoders_time_aligned(rig):
    zero = np.array([0.3, -0.2, 0.1, 0.0])
    pool = CachePool(10, rig.robot.length_mm, zero)
    filled_ring(pool, 0.5)
    t = 0.4321  # between two samples, 70 ms before the newest
    assert pool.record(t, np.array([1.0, 2.0, 199.0]), Mode.LEARNING)
    tips, lengths = pool.snapshot()
    np.testing.assert_allclose(lengths[0], rig.robot.length_mm - (ramp(t) - zero), atol=1e-12)
    np.testing.assert_array_equal(tips[0], [1.0, 2.0, 199.0])
    newest = rig.robot.length_mm - (ramp(0.5) - zero)
    assert np.max(np.abs(lengths[0] - newest)) > 0.1  # what pairing with "now" would give
    assert pool.times()[0] == t


def test_the_target_in_force_is_kept_beside_each_pair(rig):
    """What a stream's learner checks candidates on (``online_training.tip_region``): the
    target sent when the pair was recorded; without one, the tip's own x, y."""
    pool = CachePool(10, rig.robot.length_mm)
    filled_ring(pool, 0.5)
    assert pool.record(0.40, np.array([1.0, 2.0, 199.0]), Mode.LEARNING, 30.0, -20.0)
    assert pool.record(0.41, np.array([3.0, 4.0, 199.0]), Mode.LEARNING)
    assert pool.record(0.42, np.array([5.0, 6.0, 199.0]), Mode.LEARNING, math.nan, 1.0)
    np.testing.assert_array_equal(pool.sent_xy(), [[30.0, -20.0], [3.0, 4.0], [5.0, 6.0]])
    pool.clear()
    assert pool.sent_xy().shape == (0, 2)


def test_interpolation_of_curved_motion():
    ring = PositionRing(64)

    def f(t):
        return np.array([5 * math.sin(3 * t), 5 * math.cos(3 * t), 0.0, 1.0])

    for k in range(64):
        ring.push(k * DT, f(k * DT))
    out = np.empty(4)
    for t in np.linspace(0.01, 63 * DT, 37):
        assert ring.at(float(t), out)
        np.testing.assert_allclose(out, f(t), atol=5 * 9 * DT**2 / 8 + 1e-12)  # a w^2 h^2 / 8


def test_unaligned_times_refused_and_counted(rig):
    pool = CachePool(10, rig.robot.length_mm, ring_size=32)
    tip = np.array([0.0, 0.0, 200.0])
    assert not pool.record(0.0, tip, Mode.LEARNING)  # no encoder sample yet
    filled_ring(pool, 1.0)
    assert not pool.record(1.0 - 40 * DT, tip, Mode.LEARNING)  # older than the ring
    assert not pool.record(1.0 + 0.05, tip, Mode.LEARNING)  # far after the newest
    assert pool.unaligned == 3
    assert pool.record(1.0 + 0.005, tip, Mode.LEARNING)  # just after: newest sample
    assert not pool.record(0.9, np.array([math.nan, 0.0, 0.0]), Mode.LEARNING)
    assert pool.non_finite == 1 and pool.count == 1


def test_out_of_order_encoder_sample_refused():
    ring = PositionRing(8)
    assert ring.push(1.0, np.zeros(4))
    assert not ring.push(1.0, np.ones(4))
    assert not ring.push(0.5, np.ones(4))
    assert ring.out_of_order == 2 and ring.count == 1


def test_capacity_full_snapshot_copies_and_clear(rig):
    pool = CachePool.from_rig(rig)
    assert pool.capacity == rig.learning.pool_capacity
    filled_ring(pool, 0.5)
    for k in range(pool.capacity):
        assert not pool.full
        assert pool.record(0.1 + k * 1e-3, np.array([k, 0.0, 200.0]), Mode.LEARNING)
    assert pool.full
    assert not pool.record(0.45, np.array([0.0, 0.0, 200.0]), Mode.LEARNING)
    assert pool.skipped_full == 1
    tips, lengths = pool.snapshot()
    assert tips.shape == (pool.capacity, 3) and lengths.shape == (pool.capacity, 4)
    np.testing.assert_array_equal(tips[:, 0], np.arange(pool.capacity))
    tips[:] = -1.0  # a copy: the pool is unchanged
    again, _ = pool.snapshot()
    np.testing.assert_array_equal(again[:, 0], np.arange(pool.capacity))
    t_out, l_out = np.empty((pool.capacity, 3)), np.empty((pool.capacity, 4))
    assert pool.snapshot_into(t_out, l_out) == pool.capacity
    np.testing.assert_array_equal(l_out, lengths)
    pool.clear()
    assert pool.count == 0 and not pool.full
    assert pool.snapshot()[0].shape == (0, 3)
    assert pool.record(0.45, np.array([0.0, 0.0, 200.0]), Mode.LEARNING)  # ring kept
    with pytest.raises(CachePoolError, match="room"):
        pool.snapshot_into(np.empty((0, 3)), np.empty((0, 4)))


def test_pairs_from_tip_filter_match_encoders_at_frame_time(rig):
    """With the tracker 17 ms late, the pair uses the encoders at the frame's time."""
    filt = TipFilter.from_rig(rig)
    pool = CachePool.from_rig(rig)
    lat = rig.tracker.latency_s
    k_frame = 0
    for tick in range(400):
        now = tick * DT
        pool.push_positions(now, ramp(now))
        t_frame = k_frame / rig.tracker.frame_rate_hz
        if t_frame + lat <= now:  # the frame has arrived
            res = filt.fuse(1000 + k_frame, np.array([t_frame, 0.0, 200.0]), now)
            k_frame += 1
            if res in (FuseResult.ACCEPTED, FuseResult.INITIALISED) and tick > 50:
                assert pool.record(filt.fused_time_s, filt.fused_position, Mode.LEARNING)
        filt.predict(now)
    tips, lengths = pool.snapshot()
    assert len(tips) > 10
    frame_times = pool.times()
    expected = np.array([rig.robot.length_mm - ramp(t) for t in frame_times])
    np.testing.assert_allclose(lengths, expected, atol=1e-9)
    # arrival timing gives up to one tick of extra lag; the frame time is the frame's own
    assert np.max(np.abs(frame_times - tips[:, 0])) <= DT + 1e-9


def test_bad_arguments(rig):
    with pytest.raises(CachePoolError, match="capacity"):
        CachePool(0, 200.0)
    with pytest.raises(CachePoolError, match="zero_mm"):
        CachePool(10, 200.0, np.zeros(3))
    with pytest.raises(CachePoolError, match="ring size"):
        PositionRing(1)


def test_tick_allocates_nothing(rig):
    pool = CachePool(10**6, rig.robot.length_mm)
    p = np.array([1.0, -1.0, 0.5, -0.5])
    tip = np.array([3.0, 4.0, 198.0])
    times = iter([k * DT for k in range(6000)])

    def tick() -> None:
        t = next(times)
        pool.push_positions(t, p)
        pool.record(t - 0.0171, tip, Mode.LEARNING, 10.0, -5.0)

    growth, peak = tick_alloc_bytes(tick)
    assert pool.recorded > 4000
    assert growth <= 64 and peak <= TICK_ALLOC_SLACK_BYTES, (growth, peak)
