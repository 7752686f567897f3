"""Tracker model: noise, frame timing and numbering, latency, dropouts, volume, registration."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from controller.rig_config import TrackerSimParams
from simulator.tracker_model import TrackerFrame, TrackerModel, TrackerModelError

TIP = np.array([30.0, -20.0, 180.0])
TIP_R = Rotation.from_rotvec([0.2, 0.3, 0.0]).as_matrix()


def _params(**kw: object) -> TrackerSimParams:
    return dataclasses.replace(TrackerSimParams(), **kw)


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
                     "position_mm", "quaternion", "error_mm"]


def test_noise_rms_per_axis() -> None:
    model = TrackerModel(_params(noise_mm=0.25, seed=7))
    frames = _run(model, 50.0)
    assert len(frames) == 3001
    err = np.array([f.position_mm for f in frames]) - _truth(model)
    rms = np.sqrt(np.mean(err**2, axis=0))
    np.testing.assert_allclose(rms, 0.25, rtol=0.10)
    assert abs(float(np.mean(err))) < 0.02  # unbiased
    fit = np.array([f.error_mm for f in frames])
    assert 0.1 < fit.mean() < 0.3 and np.all(fit >= 0)


def test_frame_numbering_and_times_at_60hz() -> None:
    model = TrackerModel(_params(), 60.0, frame_number_start=1000)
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
    model = TrackerModel(_params(latency_s=0.017))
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
    model = TrackerModel(_params(dropout_prob=0.3, seed=11))
    frames = _run(model, 50.0)
    missing = np.array([not f.visible for f in frames])
    assert missing.mean() == pytest.approx(0.3, abs=0.03)
    lost = frames[int(np.argmax(missing))]
    assert np.all(np.isnan(lost.position_mm)) and math.isnan(lost.error_mm)
    assert all(f.visible for f in _run(TrackerModel(_params(dropout_prob=0.0)), 2.0))


def test_out_of_volume_flag() -> None:
    near = TrackerModel(_params())
    dist = float(np.linalg.norm(_truth(near)))
    assert dist > 1000.0  # the default base is ~1.2 m from the tracker
    assert not any(f.out_of_volume for f in _run(near, 0.5))
    far = TrackerModel(_params(volume_radius_mm=dist - 50.0))
    frames = _run(far, 0.5)
    assert all(f.out_of_volume for f in frames)
    assert all(f.visible and np.all(np.isfinite(f.position_mm)) for f in frames)


def test_noise_free_frame_maps_back_through_hidden_transform() -> None:
    params = _params(noise_mm=0.0)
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
