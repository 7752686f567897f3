"""Tip Kalman filter: equivalence with filterpy, noise, lag, gating, missing/stale frames."""

from __future__ import annotations

import dataclasses
import math
import types

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy.spatial.transform import Rotation

from controller.loop.tip_filter import (
    CONFIRM_FRAMES,
    REINIT_AFTER_REJECTS,
    FuseResult,
    Registration,
    TipFilter,
    TipFilterError,
)
from tests.tick_alloc import TICK_ALLOC_SLACK_BYTES, tick_alloc_bytes

RATE = 60.0
N0 = 4_000_000  # an arbitrary start frame number


def circle_tip(t: float) -> np.ndarray:
    """A 120 mm circle at ~19 mm/s, z constant (mm, frame B)."""
    w = 2 * math.pi / 20.0
    return np.array([60.0 * math.cos(w * t), 60.0 * math.sin(w * t), 190.0])


def run_circle(rig, seed: int = 3, n: int = 1500):
    """Feed a noisy circle frame by frame; return (filtered at now - truth, raw - truth)."""
    f = TipFilter.from_rig(rig)
    rng = np.random.default_rng(seed)
    lat = rig.tracker.latency_s
    errs, raws = [], []
    for k in range(n):
        t = k / RATE
        z = circle_tip(t) + rng.normal(0.0, rig.loop.measurement_noise_mm, 3)
        f.fuse(N0 + k, z, t + lat + rng.uniform(0.0, 0.003))
        now = t + lat + 0.004
        f.predict(now)
        if k > 120:
            errs.append(f.position - circle_tip(now))
            raws.append(z - circle_tip(t))
    return f, np.array(errs), np.array(raws)


@pytest.mark.parametrize("plain", [True, False])
def test_same_as_filterpy_six_state(rig, plain):
    """The constant-velocity model, and the default filter where no frame is a manoeuvre."""
    f = (TipFilter(rig.loop, rig.tracker, rig.safety, manoeuvre_sigma=math.inf,
                   manoeuvre_accel_mm_s2=0.0, max_tip_speed_mm_s=0.0)
         if plain else TipFilter.from_rig(rig))
    q, r = rig.loop.process_accel_mm_s2, rig.loop.measurement_noise_mm
    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
    kf.R = np.eye(3) * r * r
    rng = np.random.default_rng(0)
    lat = rig.tracker.latency_s
    t_prev = None
    for k in range(40):
        frame = N0 + k + (k // 7)  # some frame numbers skipped: uneven steps
        t = (frame - N0) / RATE
        z = circle_tip(t) + rng.normal(0.0, r, 3)
        res = f.fuse(frame, z, t + lat)
        if t_prev is None:
            assert res is FuseResult.INITIALISED
            kf.x = np.concatenate([z, np.zeros(3)])
            kf.P = np.diag([r * r] * 3 + [50.0**2] * 3)
        else:
            assert res is FuseResult.ACCEPTED
            dt = t - t_prev
            F = np.eye(6)
            F[:3, 3:] = np.eye(3) * dt
            blk = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
            kf.Q = np.kron(blk, np.eye(3))
            kf.predict(F=F)
            kf.update(z)
        t_prev = t
        np.testing.assert_allclose(f.fused_position, kf.x[:3], atol=1e-9)
        now = t + 0.01
        f.predict(now)
        np.testing.assert_allclose(f.position, kf.x[:3] + 0.01 * kf.x[3:], atol=1e-9)
        np.testing.assert_allclose(f.velocity, kf.x[3:], atol=1e-9)
        np.testing.assert_allclose(f.covariance(t), kf.P, rtol=1e-9, atol=1e-12)
    assert (f.manoeuvres, f.jumps, f.gated) == (0, 0, 0)


@pytest.mark.learned
def test_noise_reduced(rig):
    _, err, raw = run_circle(rig)
    rms_f = float(np.sqrt((err**2).mean()))
    rms_raw = float(np.sqrt((raw**2).mean()))
    assert rms_f < 0.85 * rms_raw, (rms_f, rms_raw)


@pytest.mark.learned
def test_lag_bounded_and_smaller_than_last_raw_frame(rig):
    """A ramp at 20 mm/s: the estimate at now has no lag; the newest raw frame is one
    latency-plus-age behind."""
    f = TipFilter.from_rig(rig)
    v = np.array([20.0, -10.0, 0.0])
    lat = rig.tracker.latency_s
    rng = np.random.default_rng(1)
    err, raw_lag = [], []
    for k in range(600):
        t = k / RATE
        z = v * t + rng.normal(0.0, rig.loop.measurement_noise_mm, 3)
        f.fuse(N0 + k, z, t + lat)
        for sub in range(4):  # four ticks per frame, as a 250 Hz loop does
            now = t + lat + sub * 0.004
            f.predict(now)
            if k > 120:
                err.append(f.position - v * now)
                raw_lag.append(np.linalg.norm(z - v * now))
    bias = np.abs(np.mean(err, axis=0))
    assert np.all(bias < 0.05), bias
    assert np.mean(raw_lag) > 0.3  # what the loop would see without the timing


def test_outlier_gated_and_counted(rig):
    f = TipFilter.from_rig(rig)
    lat = rig.tracker.latency_s
    rng = np.random.default_rng(2)
    for k in range(200):
        t = k / RATE
        z = circle_tip(t) + rng.normal(0.0, 0.25, 3)
        if k == 150:
            z = z + np.array([15.0, 0.0, 0.0])
        res = f.fuse(N0 + k, z, t + lat)
        if k == 150:
            assert res is FuseResult.GATED
            assert f.last_distance > rig.loop.gate_sigma
        f.predict(t + lat)
        if k == 150:
            assert np.linalg.norm(f.position - circle_tip(t + lat)) < 1.0
    assert f.gated == 1
    assert f.accepted == 199 - 1


def test_run_of_outliers_reinitialises(rig):
    """A real jump (e.g. a bumped marker) must not lock the filter out for good, even without
    the two-frame jump restart (tests/test_tip_filter_manoeuvre.py has that one)."""
    f = TipFilter(rig.loop, rig.tracker, rig.safety, max_tip_speed_mm_s=0.0)
    for k in range(50):
        f.fuse(N0 + k, np.array([0.0, 0.0, 200.0]), k / RATE)
    jump = np.array([30.0, 0.0, 200.0])
    results = [f.fuse(N0 + 50 + j, jump, (50 + j) / RATE)
               for j in range(REINIT_AFTER_REJECTS + 1)]
    assert results[:-1] == [FuseResult.GATED] * REINIT_AFTER_REJECTS
    assert results[-1] is FuseResult.INITIALISED
    assert f.reinitialised == 1
    np.testing.assert_allclose(f.fused_position, jump)


def test_missing_frames_predict_only(rig):
    f = TipFilter.from_rig(rig)
    v = np.array([10.0, 5.0, 0.0])
    lat = rig.tracker.latency_s
    for k in range(120):
        f.fuse(N0 + k, v * (k / RATE), k / RATE + lat)
    assert f.fuse(N0 + 120, None, 120 / RATE + lat) is FuseResult.MISSING
    assert f.fuse(N0 + 121, np.array([math.nan, 0.0, 0.0]), 121 / RATE + lat) \
        is FuseResult.MISSING
    assert f.missing == 2
    t_gap = 130 / RATE  # ten frames without a measurement
    f.predict(t_gap)
    np.testing.assert_allclose(f.position, v * t_gap, atol=0.05)
    assert not f.lost
    assert f.position_sigma_mm(t_gap) > f.position_sigma_mm(119 / RATE)
    assert f.fuse(N0 + 131, v * (131 / RATE), 131 / RATE + lat) is FuseResult.ACCEPTED


def test_stale_and_duplicate_frames_ignored(rig):
    f = TipFilter.from_rig(rig)
    for k in range(10):
        f.fuse(N0 + k, np.array([1.0, 2.0, 3.0]), k / RATE)
    before = f.fused_position.copy()
    t_before = f.fused_time_s
    assert f.fuse(N0 + 9, np.array([5.0, 5.0, 5.0]), 0.2) is FuseResult.DUPLICATE
    assert f.fuse(N0 + 4, np.array([5.0, 5.0, 5.0]), 0.2) is FuseResult.STALE
    assert (f.duplicates, f.stale) == (1, 1)
    np.testing.assert_array_equal(f.fused_position, before)
    assert f.fused_time_s == t_before


def test_timed_by_frame_number_not_arrival(rig):
    """Arrivals late by up to 30 ms: the frame time still comes from the frame number."""
    f = TipFilter.from_rig(rig)
    lat = rig.tracker.latency_s
    rng = np.random.default_rng(4)
    worst = 0.0
    for k in range(600):
        t = 5.0 + k / RATE
        late = 0.0 if k % 2 == 0 else rng.uniform(0.0, 0.03)
        f.fuse(N0 + k, circle_tip(t), t + lat + late)
        worst = max(worst, abs(f.fused_time_s - t))
    assert worst < 2e-3
    assert f.frame_time(N0 + 600) == pytest.approx(5.0 + 600 / RATE, abs=2e-3)


def test_frame_number_wraps(rig):
    f = TipFilter.from_rig(rig)
    start = (1 << 32) - 5
    for k in range(10):
        res = f.fuse((start + k) % (1 << 32), np.array([0.0, 0.0, 200.0]),
                     k / RATE + rig.tracker.latency_s)
        assert res in (FuseResult.INITIALISED, FuseResult.ACCEPTED)
    assert f.accepted == 9
    assert f.fused_time_s == pytest.approx(9 / RATE)


def test_lost_after_outage_then_restart(rig):
    f = TipFilter.from_rig(rig)
    assert f.lost  # nothing seen yet
    for k in range(30):
        f.fuse(N0 + k, np.array([0.0, 0.0, 200.0]), k / RATE)
    f.predict(29 / RATE + rig.safety.tracker_lost_s * 0.9)
    assert not f.lost
    f.predict(29 / RATE + rig.safety.tracker_lost_s + 0.01)
    assert f.lost
    k = 30 + int(RATE * (rig.safety.tracker_lost_s + 0.1))
    # back: it restarts once CONFIRM_FRAMES frames in a row agree (one frame could be an
    # outlier of a burst that outlasted the outage)
    res = [f.fuse(N0 + k + j, np.array([5.0, 0.0, 200.0]), (k + j) / RATE)
           for j in range(CONFIRM_FRAMES)]
    assert res == [FuseResult.GATED] * (CONFIRM_FRAMES - 1) + [FuseResult.INITIALISED]
    f.predict((k + CONFIRM_FRAMES - 1) / RATE)
    assert not f.lost
    assert (f.reinitialised, f.gated, f.jumps) == (1, 0, 0)


def test_registration_recovers_tip_from_tracker_model(rig):
    from simulator.tracker_model import TrackerModel, ideal_params

    params = dataclasses.replace(ideal_params(rig.plant.tracker), latency_s=0.0)
    model = TrackerModel(params, 60.0, frame_number_start=0)
    R_TB, t_TB = model.T_tracker_base()
    reg = Registration.from_tracker_pose(R_TB, t_TB, params.marker_offset_mm)
    tip = np.array([40.0, -25.0, 180.0])
    tip_R = Rotation.from_rotvec([0.2, 0.4, 0.1]).as_matrix()
    model.update(0.0, tip, tip_R)
    frame = model.latest(0.0)
    out = np.empty(3)
    reg.tracker_to_base(frame.position_mm, frame.quaternion, out=out)
    np.testing.assert_allclose(out, tip, atol=1e-6)
    # the marker offset matters: ignoring the orientation would be ~11 mm off
    naive = Registration.from_tracker_pose(R_TB, t_TB, np.zeros(3))
    assert np.linalg.norm(naive.tracker_to_base(frame.position_mm, frame.quaternion) - tip) > 5


def test_filter_copes_with_the_simulated_polaris(rig):
    """The default filter on the default tracker model's frames (anisotropic noise, drifting
    bias, outliers (here 1 % of the frames), jittered latency, dropout bursts), polled at the
    loop rate: outliers are gated, the estimate stays on the tip, frame times hold.

    An outlier on the first frame after a dropout burst is the exception: the gate is widened
    for the sharpest turn the tip could have made over the gap (q_m dt^3 / 3: ~26 mm after
    seven missing frames), so it is fused as a manoeuvre; the next frame is then gated and the
    one after confirms it as a jump, and the filter restarts on the tip two frames later."""
    from simulator.tracker_model import TrackerModel

    params = dataclasses.replace(rig.plant.tracker, outlier_prob=0.01)
    model = TrackerModel(params, rig.tracker.frame_rate_hz)
    R_TB, t_TB = model.T_tracker_base()
    reg = Registration.from_tracker_pose(R_TB, t_TB, params.marker_offset_mm)
    f = TipFilter.from_rig(rig)

    def pose(t: float) -> tuple[np.ndarray, np.ndarray]:
        tip = circle_tip(t)
        phi = math.atan2(tip[1], tip[0])
        return tip, Rotation.from_rotvec([-0.6 * math.sin(phi), 0.6 * math.cos(phi), 0.0]
                                         ).as_matrix()

    per_tick = round(1000 / rig.loop.rate_hz)
    last, p_B = None, np.empty(3)
    outliers = gated = after_gap = gated_inliers = missing = 0
    prev_missing, recovering = False, 0
    fused_err, raw_err, time_err = [], [], []
    for j in range(60_001):  # 60 s of plant steps at 1 kHz, the loop polling every 4th
        t = j * 1e-3
        model.update(t, *pose(t))
        if j % per_tick:
            continue
        frame = model.latest(t)
        if frame is None or frame.frame_number == last:
            continue
        last = frame.frame_number
        truth = circle_tip(math.ceil(frame.t_s * 1000 - 1e-9) * 1e-3)  # the pose it sampled
        if not frame.visible:
            missing += 1
            prev_missing = True
            assert f.fuse(frame.frame_number, None, t) is FuseResult.MISSING
            continue
        reg.tracker_to_base(frame.position_mm, frame.quaternion, out=p_B)
        is_outlier = np.linalg.norm(p_B - truth) > 2.0  # noise alone: < 1.2 mm
        res = f.fuse(frame.frame_number, p_B, t)
        if is_outlier:
            outliers += 1
            if res is FuseResult.GATED:
                gated += 1
            else:
                assert prev_missing, f"an outlier at {t:.3f} s was fused: {res!r}"
                after_gap += 1
                recovering = CONFIRM_FRAMES + 1
        else:
            gated_inliers += res is FuseResult.GATED and not recovering
        prev_missing = False
        time_err.append(f.frame_time(frame.frame_number) - frame.t_s)
        if recovering:
            recovering -= 1
            if not recovering:  # back on the tip once CONFIRM_FRAMES good ones agree
                assert np.linalg.norm(f.fused_position - truth) < 0.5
            continue
        if t > 2.0 and not is_outlier:
            raw_err.append(p_B - truth)
            fused_err.append(f.fused_position - truth)
    assert outliers > 15 and gated + after_gap == outliers and after_gap <= 2
    assert gated_inliers <= 2
    assert missing > 0
    fused_err, raw_err = np.array(fused_err), np.array(raw_err)
    rms_fused = np.sqrt(np.mean(fused_err**2, axis=0))
    rms_raw = np.sqrt(np.mean(raw_err**2, axis=0))
    assert np.all(rms_fused < 0.8 * rms_raw)
    assert np.abs(fused_err).max() < 1.0  # no gated outlier pulled the estimate off
    # frame times from numbers and jittered arrivals: the filter assumes 14 ms where the
    # shortest is 11 ms, and the loop polls every 4 ms, so they sit a few ms early, no more
    time_err = np.array(time_err[10:])
    assert -0.006 < time_err.min() and time_err.max() < 0.002


def test_registration_with_marker_rotation_matches_calibration_result():
    """A marker mounted turned against the tip axes: the offset is taken in marker axes."""
    rng = np.random.default_rng(7)
    R_TB = Rotation.from_rotvec([0.05, -0.03, 0.2]).as_matrix()
    t_TB = np.array([35.0, -20.0, -1200.0])
    offset = np.array([0.8, -0.5, 11.2])
    q_tip_m = Rotation.from_rotvec([0.0, 0.0, 0.7])  # R_tip<-M
    calib = types.SimpleNamespace(
        R_tb=R_TB, t_tb=t_TB, marker_offset_mm=tuple(offset),
        marker_rotation=tuple(q_tip_m.as_quat(scalar_first=True)))
    reg = Registration.from_calibration(calib)
    for _ in range(5):
        tip = rng.normal(0.0, 50.0, 3) + np.array([0.0, 0.0, 180.0])
        R_tip = Rotation.from_rotvec(rng.normal(0.0, 0.4, 3)).as_matrix()  # B <- tip
        p_marker_T = R_TB @ (tip + R_tip @ offset) + t_TB
        R_TM = R_TB @ R_tip @ q_tip_m.as_matrix()
        q_T = Rotation.from_matrix(R_TM).as_quat(scalar_first=True)
        np.testing.assert_allclose(reg.tracker_to_base(p_marker_T, q_T), tip, atol=1e-9)


def test_registration_refuses_bad_input():
    with pytest.raises(TipFilterError, match="R is not a rotation"):
        Registration(np.diag([1.0, 1.0, -1.0]), np.zeros(3), np.zeros(3))
    with pytest.raises(TipFilterError, match="marker_rotation is not a rotation"):
        Registration(np.eye(3), np.zeros(3), np.zeros(3), 2.0 * np.eye(3))
    with pytest.raises(TipFilterError, match="t must be finite"):
        Registration(np.eye(3), np.array([0.0, math.nan, 0.0]), np.zeros(3))
    with pytest.raises(TipFilterError, match=r"\(3, 3\)"):
        Registration(np.eye(2), np.zeros(3), np.zeros(3))
    reg = Registration.identity()
    with pytest.raises(TipFilterError, match="quaternion"):
        reg.tracker_to_base(np.zeros(3), np.zeros(4))


def test_tick_allocates_nothing(rig):
    f = TipFilter.from_rig(rig)
    reg = Registration.identity((0.0, 0.0, 10.0))
    p_T = np.array([10.0, 0.0, 200.0])
    q_T = np.array([1.0, 0.0, 0.0, 0.0])
    p_B = np.empty(3)
    # inputs made beforehand: the harness itself must not allocate per call
    ticks = iter([(N0 + k // 4, k * 0.004, k * 0.004 + 0.001) for k in range(5000)])

    def tick() -> None:
        frame, received, now = next(ticks)
        reg.tracker_to_base(p_T, q_T, out=p_B)
        f.fuse(frame, p_B, received)
        f.predict(now)
        _ = f.lost

    growth, peak = tick_alloc_bytes(tick)  # 3000 warm-up + 2000 measured ticks
    assert f.accepted == 5000 // 4 - 1 and f.duplicates == 5000 - 5000 // 4
    assert growth <= 64 and peak <= TICK_ALLOC_SLACK_BYTES, (growth, peak)
