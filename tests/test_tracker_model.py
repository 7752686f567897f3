"""Tracker model: anisotropic noise, drifting bias, outliers, frame timing and numbering, latency
and its jitter, dropouts (bursts, facing away), volume, registration, seeded determinism."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from controller.rig_config import TrackerSimParams
from simulator.tracker_model import (
    TrackerFrame,
    TrackerModel,
    TrackerModelError,
    ideal_params,
    with_noise,
)

TIP = np.array([30.0, -20.0, 180.0])
TIP_R = Rotation.from_rotvec([0.2, 0.3, 0.0]).as_matrix()


def _params(**kw: object) -> TrackerSimParams:
    """The default tracker, every error on, with ``kw`` changed."""
    return dataclasses.replace(TrackerSimParams(), **kw)


def _ideal(**kw: object) -> TrackerSimParams:
    """The default geometry without any tracker error, then ``kw``: one effect at a time."""
    return dataclasses.replace(ideal_params(TrackerSimParams()), **kw)


def _frames(model: TrackerModel, n: int, tip: np.ndarray = TIP,
            tip_R: np.ndarray = TIP_R) -> list[TrackerFrame]:
    """Drive the model once per frame time (one frame per call) for ``n`` frames, fixed pose."""
    out: list[TrackerFrame] = []
    for k in range(n):
        model.update(k / model.frame_rate_hz, tip, tip_R)
        out.append(model.latest(math.inf))
    return out


def _run(model: TrackerModel, seconds: float, dt: float = 1e-3) -> list[TrackerFrame]:
    """Drive the model at 1 kHz with a fixed pose; return every frame produced, in order."""
    frames: list[TrackerFrame] = []
    seen = model.frames_produced
    for i in range(round(seconds / dt) + 1):
        model.update(i * dt, TIP, TIP_R)
        if model.frames_produced > seen:
            seen = model.frames_produced
            frames.append(model.latest(math.inf))  # the newest, latency aside
    return frames


def _truth(model: TrackerModel) -> np.ndarray:
    R, t = model.T_tracker_base()
    return R @ model.marker_in_base(TIP, TIP_R) + t


def test_fields_exactly() -> None:
    names = [f.name for f in dataclasses.fields(TrackerFrame)]
    assert names == ["frame_number", "t_s", "available_s", "visible", "out_of_volume",
                     "position_mm", "quaternion", "error_mm", "reference"]


def test_noise_rms_per_axis_larger_along_the_viewing_axis() -> None:
    model = TrackerModel(_ideal(noise_mm=0.1, noise_axial_mm=0.3, seed=7))
    frames = _run(model, 50.0)
    assert len(frames) == 3001
    err = np.array([f.position_mm for f in frames]) - _truth(model)
    rms = np.sqrt(np.mean(err**2, axis=0))
    # 3001 frames: an RMS is known to 1.3 %
    np.testing.assert_allclose(rms, [0.1, 0.1, 0.3], rtol=0.10)
    assert abs(float(np.mean(err))) < 0.02  # unbiased
    fit = np.array([f.error_mm for f in frames])
    sigma = math.sqrt((2 * 0.1**2 + 0.3**2) / 3)  # the per-axis RMS the fit error scales with
    assert fit.mean() == pytest.approx(0.6 * sigma, rel=0.05) and np.all(fit >= 0)


def test_default_noise_is_anisotropic_by_the_depth_ratio() -> None:
    d = TrackerSimParams()
    assert d.noise_axial_mm > 2.0 * d.noise_mm
    model = TrackerModel(_ideal(noise_mm=d.noise_mm, noise_axial_mm=d.noise_axial_mm, seed=5))
    err = np.array([f.position_mm for f in _frames(model, 6000)]) - _truth(model)
    rms = np.sqrt(np.mean(err**2, axis=0))
    ratio = rms[2] / math.sqrt(0.5 * (rms[0] ** 2 + rms[1] ** 2))
    assert ratio == pytest.approx(d.noise_axial_mm / d.noise_mm, rel=0.06)
    assert abs(rms[0] / rms[1] - 1.0) < 0.06


def test_with_noise_scales_both_axes_and_zero_is_ideal() -> None:
    d = TrackerSimParams()
    p = with_noise(d, 2 * d.noise_mm)
    assert p.noise_mm == 2 * d.noise_mm and p.noise_axial_mm == pytest.approx(2 * d.noise_axial_mm)
    assert p.bias_mm == d.bias_mm and p.outlier_prob == d.outlier_prob
    assert with_noise(d, 0.0) == ideal_params(d)
    ideal = ideal_params(d)
    assert (ideal.noise_mm, ideal.noise_axial_mm, ideal.bias_mm, ideal.outlier_prob,
            ideal.latency_jitter_s, ideal.dropout_prob, ideal.max_facing_deg) == \
        (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 180.0)


def test_frame_numbering_and_times_at_60hz() -> None:
    model = TrackerModel(_ideal(noise_mm=0.25, noise_axial_mm=0.25), 60.0,
                         frame_number_start=1000)
    frames: list[TrackerFrame] = []
    for i in range(1001):  # 0 .. 1 s at 1 kHz, the tip moving 1 mm per ms along x
        t = i * 1e-3
        model.update(t, TIP + np.array([i, 0.0, 0.0]), TIP_R)
        f = model.latest(math.inf)
        if f is not None and (not frames or f.frame_number != frames[-1].frame_number):
            frames.append(f)
    assert [f.frame_number for f in frames] == list(range(1000, 1061))
    np.testing.assert_allclose([f.t_s for f in frames], np.arange(61) / 60.0, atol=1e-12)
    # each frame holds the pose of the first step at or after its frame time
    R, t = model.T_tracker_base()
    for f in frames[1:10]:
        step = math.ceil(f.t_s * 1000 - 1e-9)
        expect = R @ model.marker_in_base(TIP + np.array([step, 0.0, 0.0]), TIP_R) + t
        assert np.linalg.norm(f.position_mm - expect) < 2.0  # noise 0.25, a step moves 1 mm


def test_frame_number_start_is_arbitrary_but_seeded() -> None:
    a = TrackerModel(_params(seed=3))
    b = TrackerModel(_params(seed=3))
    fa, fb = _run(a, 0.2), _run(b, 0.2)
    assert fa[0].frame_number == fb[0].frame_number
    np.testing.assert_array_equal(fa[-1].position_mm, fb[-1].position_mm)
    c = TrackerModel(_params(seed=4))
    assert _run(c, 0.2)[-1].position_mm.tolist() != fa[-1].position_mm.tolist()


def test_latency_honoured() -> None:
    model = TrackerModel(_ideal(latency_s=0.017))
    assert model.latest(0.0) is None
    model.update(0.0, TIP, TIP_R)
    assert model.latest(0.0169) is None
    f0 = model.latest(0.017)
    assert f0 is not None and f0.t_s == 0.0 and f0.available_s == pytest.approx(0.017)
    for i in range(1, 101):
        model.update(i * 1e-3, TIP, TIP_R)
    # frames 0..6 exist (t <= 0.1); at t = 0.1 only those with t_k + 0.017 <= 0.1 are out
    f = model.latest(0.1)
    assert f is not None
    assert f.t_s == pytest.approx(4 / 60.0)  # 5/60 + 0.017 = 0.1003 > 0.1
    assert model.latest(5 / 60.0 + 0.017).t_s == pytest.approx(5 / 60.0)
    assert model.latest(10.0).t_s == pytest.approx(6 / 60.0)


def test_dropout_rate() -> None:
    model = TrackerModel(_ideal(dropout_prob=0.3, dropout_burst_frames=1.0, seed=11))
    frames = _run(model, 50.0)
    missing = np.array([not f.visible for f in frames])
    assert missing.mean() == pytest.approx(0.3, abs=0.03)
    lost = frames[int(np.argmax(missing))]
    assert np.all(np.isnan(lost.position_mm)) and math.isnan(lost.error_mm)
    assert all(f.visible for f in _run(TrackerModel(_ideal(dropout_prob=0.0)), 2.0))
    assert not any(f.visible for f in _run(TrackerModel(_ideal(dropout_prob=1.0,
                                                               dropout_burst_frames=4.0)), 2.0))


def _bursts(missing: np.ndarray) -> np.ndarray:
    """Lengths of the runs of True in a bool array."""
    edges = np.diff(np.concatenate(([0], missing.astype(int), [0])))
    return np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)


def test_dropouts_come_in_bursts() -> None:
    for burst, seed, n in ((5.0, 3, 40_000), (1.0, 4, 20_000)):
        model = TrackerModel(_ideal(dropout_prob=0.1, dropout_burst_frames=burst, seed=seed))
        missing = np.array([not f.visible for f in _frames(model, n)])
        lengths = _bursts(missing)
        # the share holds whatever the bursts (its error, with correlated frames: < 0.005)
        assert missing.mean() == pytest.approx(0.1, abs=0.025)
        # mean burst = dropout_burst_frames / (1 - p): 5.56 (error 0.19) and 1.11 (0.01)
        assert lengths.mean() == pytest.approx(burst / 0.9, rel=0.15)
        if burst > 1:
            assert np.mean(lengths >= 5) > 0.3  # bursts, not isolated frames (expected 0.45)
        else:
            assert np.mean(lengths == 1) > 0.85


def test_marker_facing_away_is_reported_missing() -> None:
    model = TrackerModel(_ideal(max_facing_deg=60.0))
    seen, lost = 0, 0
    k = 0
    for bend in np.linspace(0.0, 1.6, 17):
        for phi in np.linspace(0.0, 2 * math.pi, 12, endpoint=False):
            R = Rotation.from_rotvec([-math.sin(phi) * bend, math.cos(phi) * bend, 0.0]).as_matrix()
            tip = np.array([90.0 * math.cos(phi) * bend, 90.0 * math.sin(phi) * bend, 180.0])
            angle = model.facing_angle_deg(tip, R)
            if abs(angle - 60.0) < 0.5:
                continue  # not a test of rounding at the threshold
            model.update(k / 60.0, tip, R)
            k += 1
            frame = model.latest(math.inf)
            assert frame.visible == (angle <= 60.0), angle
            seen += frame.visible
            lost += not frame.visible
    assert seen > 50 and lost > 50
    # a straight robot's marker faces the camera: the default rig hangs it towards it
    straight = TrackerModel(_params())
    assert straight.facing_angle_deg(np.array([0.0, 0.0, 200.0]), np.eye(3)) < 10.0


def test_default_workspace_faces_the_camera() -> None:
    """The default rig's bends up to the workspace's edge stay below the facing limit: the
    registration sweep's, the largest data-collection circle's (r = 108 mm, ~1.25 rad) and
    the workspace radius's (130 mm, ~1.63 rad), as constant-curvature poses."""
    from controller.rig_config import load_rig

    rig = load_rig()
    model = TrackerModel(rig.plant.tracker)
    s = rig.robot.length_mm
    worst = 0.0
    for bend in (rig.calibration.registration_bend_rad, 1.25, 1.63):
        for phi in np.linspace(0.0, 2 * math.pi, 36, endpoint=False):
            r = s / bend * (1 - math.cos(bend))
            tip = np.array([r * math.cos(phi), r * math.sin(phi), s * math.sin(bend) / bend])
            R = Rotation.from_rotvec([-math.sin(phi) * bend, math.cos(phi) * bend, 0.0]).as_matrix()
            worst = max(worst, model.facing_angle_deg(tip, R))
        if bend == 1.63:
            assert abs(math.hypot(tip[0], tip[1]) - rig.safety.workspace_radius_mm) < 1.0
    assert worst < rig.plant.tracker.max_facing_deg - 5.0


def test_drifting_bias_random_walk() -> None:
    tau, sigma = 2.0, 0.05
    model = TrackerModel(_ideal(bias_mm=sigma, bias_time_s=tau, seed=9))
    n = 12_000  # 200 s: 100 correlation times
    b = np.array([f.position_mm for f in _frames(model, n)]) - _truth(model)
    np.testing.assert_allclose(b[-1], model.bias_mm, atol=1e-9)  # the frame's error is the bias
    # stationary RMS (error of the estimate with 3 x 100 correlation times: ~6 %)
    assert np.sqrt(np.mean(b**2)) == pytest.approx(sigma, rel=0.25)
    # drift over a lag: 2 sigma^2 (1 - exp(-lag / tau)), smooth from frame to frame (the
    # estimates' errors: 0.5 %, 2 % and 4 %)
    for lag_frames, rel in ((1, 0.15), (30, 0.15), (120, 0.25)):
        d = b[lag_frames:] - b[:-lag_frames]
        expect = sigma * math.sqrt(2 * (1 - math.exp(-lag_frames / 60.0 / tau)))
        assert np.sqrt(np.mean(d**2)) == pytest.approx(expect, rel=rel), lag_frames
    # the default: a few hundredths of a mm over a minute (2 sigma^2 (1 - e^-0.2))
    d = TrackerSimParams()
    minute = d.bias_mm * math.sqrt(2 * (1 - math.exp(-60.0 / d.bias_time_s)))
    assert 0.01 < minute < 0.1


def test_outliers_rate_size_and_fit_error() -> None:
    model = TrackerModel(_ideal(noise_mm=0.1, noise_axial_mm=0.25, outlier_prob=0.02,
                                outlier_mm=5.0, seed=13))
    n = 12_000
    frames = _frames(model, n)
    err = np.linalg.norm(np.array([f.position_mm for f in frames]) - _truth(model), axis=1)
    fit = np.array([f.error_mm for f in frames])
    out = err > 1.5  # noise alone: 1.5 mm is 6 sigma on z
    assert out.mean() == pytest.approx(0.02, abs=0.005)  # 240 expected, error 15
    # 0.5-1.5 x outlier_mm, plus noise
    assert err[out].min() > 1.8 and err[out].max() < 8.5
    assert np.median(err[out]) == pytest.approx(5.0, rel=0.2)  # its error: 0.12 mm
    # the tracker reports a worse fit for them
    assert fit[out].min() > 0.4 > 0.2 > fit[~out].max()
    # none without outlier_prob, the same noise otherwise
    clean = TrackerModel(_ideal(noise_mm=0.1, noise_axial_mm=0.25, seed=13))
    err_c = np.linalg.norm(np.array([f.position_mm for f in _frames(clean, n)]) - _truth(clean),
                           axis=1)
    assert err_c.max() < 1.5
    np.testing.assert_array_equal(err_c[~out], err[~out])


def test_latency_jitter_range_and_order() -> None:
    model = TrackerModel(_ideal(latency_s=0.011, latency_jitter_s=0.006, seed=17))
    frames = _frames(model, 12_000)
    lat = np.array([f.available_s - f.t_s for f in frames])
    assert lat.min() >= 0.011 - 1e-12 and lat.max() <= 0.017 + 1e-12
    assert lat.min() < 0.0112 and lat.max() > 0.0168  # the whole range is used
    assert lat.mean() == pytest.approx(0.014, abs=3e-4)  # uniform: mean 14 ms, SD 1.73 ms
    assert lat.std() == pytest.approx(0.006 / math.sqrt(12), rel=0.1)
    # a jitter beyond the frame period still keeps the frames in order
    model = TrackerModel(_ideal(latency_s=0.01, latency_jitter_s=0.05, seed=17))
    newest, avail = -1, {}
    for i in range(5001):  # 5 s at 1 kHz, polling as the emulator does
        model.update(i * 1e-3, TIP, TIP_R)
        last = model.latest(math.inf)
        avail[last.frame_number] = last.available_s
        f = model.latest(i * 1e-3)
        if f is not None:
            assert f.frame_number >= newest
            newest = f.frame_number
    assert len(avail) == 301
    assert np.all(np.diff([avail[k] for k in sorted(avail)]) >= 0.0)
    lat = np.array([avail[k] for k in sorted(avail)]) - np.arange(301) / 60.0
    assert lat.max() > 0.03  # the jitter did reach past a frame period


def test_seeded_determinism_whatever_the_outcomes() -> None:
    a = _frames(TrackerModel(_params(seed=21)), 3000)
    b = _frames(TrackerModel(_params(seed=21)), 3000)
    for fa, fb in zip(a, b, strict=True):
        assert (fa.frame_number, fa.available_s, fa.visible) == \
            (fb.frame_number, fb.available_s, fb.visible)
        np.testing.assert_array_equal(fa.position_mm, fb.position_mm)
        np.testing.assert_array_equal(fa.quaternion, fb.quaternion)
    # the stream draws the same numbers whatever the frame's outcome: without outliers and
    # dropouts (and seen at any angle) the other frames are the same to the bit
    c = _frames(TrackerModel(_params(seed=21, outlier_prob=0.0, dropout_prob=0.0,
                                     max_facing_deg=180.0)), 3000)
    truth = _truth(TrackerModel(_params()))
    compared = 0
    for fa, fc in zip(a, c, strict=True):
        assert fa.available_s == fc.available_s and fc.visible
        if fa.visible and np.linalg.norm(fa.position_mm - truth) < 1.5:
            np.testing.assert_array_equal(fa.position_mm, fc.position_mm)
            np.testing.assert_array_equal(fa.quaternion, fc.quaternion)
            compared += 1
    assert compared > 2900
    assert sum(not f.visible for f in a) > 0  # the default rig does drop frames


def test_out_of_volume_flag() -> None:
    near = TrackerModel(_ideal())
    dist = float(np.linalg.norm(_truth(near)))
    assert dist > 1000.0  # the default base is ~1.2 m from the tracker
    assert not any(f.out_of_volume for f in _run(near, 0.5))
    far = TrackerModel(_ideal(volume_radius_mm=dist - 50.0))
    frames = _run(far, 0.5)
    assert all(f.out_of_volume for f in frames)
    assert all(f.visible and np.all(np.isfinite(f.position_mm)) for f in frames)


def test_noise_free_frame_maps_back_through_hidden_transform() -> None:
    params = _ideal()
    model = TrackerModel(params)
    frame = _run(model, 0.0)[0]
    R, t = model.T_tracker_base()
    np.testing.assert_allclose(R, Rotation.from_rotvec(params.base_in_tracker_rotvec).as_matrix())
    back = R.T @ (frame.position_mm - t)
    expect = TIP + TIP_R @ np.asarray(params.marker_offset_mm)
    np.testing.assert_allclose(back, expect, atol=1e-9)
    np.testing.assert_allclose(model.marker_in_base(TIP, TIP_R), expect)
    q = frame.quaternion
    assert q[0] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
    R_marker = Rotation.from_quat(q, scalar_first=True).as_matrix()
    np.testing.assert_allclose(R.T @ R_marker, TIP_R, atol=1e-12)
    assert frame.error_mm == 0.0
    with pytest.raises(ValueError):
        frame.position_mm[0] = 0.0


def test_bad_input_refused() -> None:
    with pytest.raises(TrackerModelError, match="frame_rate_hz"):
        TrackerModel(_params(), 0.0)
    model = TrackerModel(_params())
    model.update(1.0, TIP, TIP_R)
    with pytest.raises(TrackerModelError, match="time went back"):
        model.update(0.5, TIP, TIP_R)
    with pytest.raises(TrackerModelError, match=r"\(3,\) and \(3, 3\)"):
        model.update(2.0, TIP[:2], TIP_R)
    with pytest.raises(TrackerModelError, match="finite"):
        model.update(3.0, np.array([np.nan, 0.0, 0.0]), TIP_R)
