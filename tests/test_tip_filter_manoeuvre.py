"""Tip filter at manoeuvres: corners followed, single outliers rejected, two-frame jumps taken."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.loop.tip_filter import (
    CONFIRM_FRAMES,
    REINIT_AFTER_REJECTS,
    FuseResult,
    TipFilter,
    TipFilterError,
)
from tests.tick_alloc import TICK_ALLOC_SLACK_BYTES, tick_alloc_bytes

pytestmark = pytest.mark.learned  # rerun on another CPU's code paths: tests/test_cpu_paths.py

RATE = 60.0
N0 = 4_000_000
SIDE_MM, SPEED_MM_S = 100.0, 48.0  # the rectangle's tip speed in 10 s loops
SIDE_S = SIDE_MM / SPEED_MM_S
TICK_S = 0.004  # 250 Hz loop


def square(t: float) -> np.ndarray:
    """A 100 mm square at 48 mm/s with sharp 90 degree corners every SIDE_S (mm, frame B)."""
    u = t % (4 * SIDE_S)
    i = int(u // SIDE_S)
    w = (u - i * SIDE_S) * SPEED_MM_S
    c = ((0.0, 0.0), (SIDE_MM, 0.0), (SIDE_MM, SIDE_MM), (0.0, SIDE_MM))[i]
    d = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[i]
    return np.array([c[0] + d[0] * w, c[1] + d[1] * w, 200.0])


def old_filter(rig) -> TipFilter:
    """The plain constant-velocity filter (no manoeuvre adaptation, no jumps)."""
    return TipFilter(rig.loop, rig.tracker, rig.safety, manoeuvre_sigma=math.inf,
                     manoeuvre_accel_mm_s2=0.0, max_tip_speed_mm_s=0.0)


def track_square(f: TipFilter, rig, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Three laps at 250 Hz, frames at 60 Hz with noise and the rig's latency; the x-y error
    at "now" 0.08-0.12 s after each corner of laps 2-3, and on the straight parts."""
    rng = np.random.default_rng(seed)
    lat = rig.tracker.latency_s
    k_next = 0
    t_err = []
    for i in range(int(3 * 4 * SIDE_S / TICK_S)):
        now = i * TICK_S
        while k_next / RATE + lat <= now:
            t = k_next / RATE
            z = square(t) + rng.normal(0.0, rig.loop.measurement_noise_mm, 3)
            f.fuse(N0 + k_next, z, now)
            k_next += 1
        f.predict(now)
        t_err.append((now, float(np.hypot(*(f.position[:2] - square(now)[:2])))))
    e = np.array(t_err)
    corners = np.arange(4, 12) * SIDE_S
    after = np.concatenate([e[(e[:, 0] >= c + 0.08) & (e[:, 0] < c + 0.12), 1] for c in corners])
    straight = np.concatenate([e[(e[:, 0] >= c + 0.5) & (e[:, 0] < c + SIDE_S - 0.1), 1]
                               for c in corners])
    return after, straight


@pytest.mark.parametrize("seed", [0, 1])
def test_corner_followed(rig, seed):
    """After a sharp corner the estimate is back on the path within a point period (0.1 s);
    the plain constant-velocity filter overshoots, gates the frames and restarts at rest."""
    new = TipFilter.from_rig(rig)
    after, straight = track_square(new, rig, seed)
    old = old_filter(rig)
    after_old, straight_old = track_square(old, rig, seed)
    assert after.mean() < 1.0, after.mean()
    assert after_old.mean() > 2.0, after_old.mean()  # what the corners did before
    assert new.manoeuvres > 0
    assert new.gated < old.gated
    # straight-line noise: no worse than the plain filter's
    rms, rms_old = np.sqrt((straight**2).mean()), np.sqrt((straight_old**2).mean())
    assert rms < 1.05 * rms_old, (rms, rms_old)


def _ramp(f: TipFilter, rig, n: int, v: np.ndarray, start_k: int = 0, seed: int = 5,
          offsets: dict[int, np.ndarray] | None = None) -> list[FuseResult]:
    rng = np.random.default_rng(seed)
    lat = rig.tracker.latency_s
    out = []
    for k in range(start_k, start_k + n):
        t = k / RATE
        z = v * t + np.array([0.0, 0.0, 200.0]) + rng.normal(0.0, 0.25, 3)
        if offsets and k in offsets:
            z = z + offsets[k]
        out.append(f.fuse(N0 + k, z, t + lat))
    return out


def test_single_outlier_still_rejected(rig):
    f = TipFilter.from_rig(rig)
    v = np.array([40.0, 0.0, 0.0])
    res = _ramp(f, rig, 200, v, offsets={150: np.array([0.0, 8.0, 0.0])})
    assert res[150] is FuseResult.GATED
    assert res[151] is FuseResult.ACCEPTED  # the next frame is near the prediction again
    assert (f.gated, f.jumps, f.reinitialised) == (1, 0, 0)
    now = 199 / RATE + rig.tracker.latency_s
    f.predict(now)
    np.testing.assert_allclose(f.position[:2], (v * now)[:2], atol=0.6)


def test_two_outliers_far_apart_stay_rejected(rig):
    """Two consecutive outliers in different directions are not one jump."""
    f = TipFilter.from_rig(rig)
    res = _ramp(f, rig, 200, np.array([40.0, 0.0, 0.0]),
                offsets={150: np.array([0.0, 12.0, 0.0]), 151: np.array([0.0, -12.0, 0.0])})
    assert res[150:153] == [FuseResult.GATED, FuseResult.GATED, FuseResult.ACCEPTED]
    assert (f.gated, f.jumps) == (2, 0)


def test_two_frame_jump_is_a_manoeuvre(rig):
    """The tip turns from +x to +y within one frame (a jump beyond the gate): the second frame
    confirms the first, the filter restarts with the new velocity, not at rest."""
    f = TipFilter.from_rig(rig)
    lat = rig.tracker.latency_s
    _ramp(f, rig, 120, np.array([40.0, 0.0, 0.0]))
    corner = 119 / RATE * np.array([40.0, 0.0, 0.0])
    vy = 150.0  # mm/s: 2.5 mm a frame, far outside the gate of the old direction
    res = []
    for j in range(1, CONFIRM_FRAMES + 2):
        z = corner + np.array([0.0, vy * j / RATE, 200.0])
        res.append(f.fuse(N0 + 119 + j, z, (119 + j) / RATE + lat))
    assert res == [FuseResult.GATED] * (CONFIRM_FRAMES - 1) + [FuseResult.INITIALISED,
                                                                FuseResult.ACCEPTED]
    assert (f.jumps, f.reinitialised, f.gated) == (1, 1, 0)
    f.predict((119 + CONFIRM_FRAMES + 1) / RATE + lat)
    assert f.velocity[1] > 0.7 * vy  # the restart kept the motion (a zero-velocity one: 0)
    assert abs(f.velocity[0]) < 0.3 * vy


def test_a_jump_beyond_the_tips_reach_is_measured(rig):
    """``last_jump_mm``: how much farther a confirmed jump's first frame lies from the last
    accepted estimate than the tip can move meanwhile. A turn (the test above) is within
    reach: 0. A camera moved by 50 mm: the frames step 50 mm in one frame and go on: ~50 mm
    less the reach of one frame (max_tip_speed_mm_s / 60 Hz + the jump tolerance)."""
    lat = rig.tracker.latency_s
    f = TipFilter.from_rig(rig)
    _ramp(f, rig, 120, np.array([40.0, 0.0, 0.0]))
    corner = 119 / RATE * np.array([40.0, 0.0, 0.0])
    for j in range(1, CONFIRM_FRAMES + 1):
        f.fuse(N0 + 119 + j, corner + np.array([0.0, 150.0 * j / RATE, 200.0]),
               (119 + j) / RATE + lat)
    assert f.jumps == 1 and f.last_jump_mm == 0.0 == f.max_jump_mm
    f = TipFilter.from_rig(rig)
    _ramp(f, rig, 120, np.array([40.0, 0.0, 0.0]))
    shift = np.array([-50.0, 3.0, 1.0])  # the camera moved: every frame after it is offset
    for j in range(120, 120 + CONFIRM_FRAMES):
        f.fuse(N0 + j, j / RATE * np.array([40.0, 0.0, 0.0]) + [0.0, 0.0, 200.0] + shift,
               j / RATE + lat)
    reach = f.max_speed / RATE + f.jump_tol
    assert f.jumps == 1 and f.last_jump_mm == f.max_jump_mm
    step = shift + np.array([40.0 / RATE, 0.0, 0.0])  # and the frame's own motion
    assert abs(f.last_jump_mm - (np.linalg.norm(step) - reach)) < 0.5


def test_jump_to_rest_restarts_without_ringing(rig):
    """A marker knocked 30 mm (two frames agree): restart there with ~zero velocity."""
    f = TipFilter.from_rig(rig)
    for k in range(100):
        f.fuse(N0 + k, np.array([0.0, 0.0, 200.0]), k / RATE)
    moved = np.array([30.0, 0.0, 200.0])
    for j in range(CONFIRM_FRAMES - 1):
        assert f.fuse(N0 + 100 + j, moved, (100 + j) / RATE) is FuseResult.GATED
    last = 100 + CONFIRM_FRAMES - 1
    assert f.fuse(N0 + last, moved, last / RATE) is FuseResult.INITIALISED
    f.predict(last / RATE + 0.02)
    np.testing.assert_allclose(f.position, moved, atol=1e-9)


def test_a_burst_of_scattered_outliers_is_never_followed(rig):
    """Two seconds of frames each 40 mm off the tip in a direction of its own (reflections; the
    simulator's ``outliers 2 40``): no restart at an outlier, the estimate stays near the tip,
    and the first good frames after the burst bring the filter back."""
    f = TipFilter.from_rig(rig)
    tip = np.array([0.0, 0.0, 200.0])
    for k in range(60):
        f.fuse(N0 + k, tip, k / RATE)
    rng = np.random.default_rng(3)
    worst = 0.0
    for k in range(60, 180):
        u = rng.normal(size=3)
        assert f.fuse(N0 + k, tip + 40.0 * u / np.linalg.norm(u), k / RATE) is FuseResult.GATED
        f.predict(k / RATE)
        worst = max(worst, float(np.linalg.norm(f.position - tip)))
    assert worst < 1.0, worst
    assert (f.reinitialised, f.jumps, f.gated) == (0, 0, 120)
    assert f.lost  # no frame accepted for 2 s: the loop holds meanwhile
    for k in range(180, 180 + CONFIRM_FRAMES):
        f.fuse(N0 + k, tip, k / RATE)
    f.predict((180 + CONFIRM_FRAMES - 1) / RATE)
    assert not f.lost and f.reinitialised == 1
    np.testing.assert_allclose(f.position, tip, atol=1e-6)


def test_clustered_gated_frames_restart_at_the_newest(rig):
    """Gated frames that never agree in pairs but sit in one place (noise far above the
    filter's, round a point the filter does not reach): the backstop restart after
    REINIT_AFTER_REJECTS of them comes."""
    f = TipFilter.from_rig(rig)
    for k in range(50):
        f.fuse(N0 + k, np.array([0.0, 0.0, 200.0]), k / RATE)
    step = 1.5 * (f.max_speed / RATE + f.jump_tol)  # beyond reach of the frame before
    res = []
    for j in range(REINIT_AFTER_REJECTS):
        off = step / 2 if j % 2 == 0 else -step / 2
        res.append(f.fuse(N0 + 50 + j, np.array([30.0 + off, 0.0, 200.0]), (50 + j) / RATE))
    assert res[:-1] == [FuseResult.GATED] * (REINIT_AFTER_REJECTS - 1)
    assert res[-1] is FuseResult.INITIALISED
    assert (f.reinitialised, f.jumps) == (1, 0)


def test_frame_above_the_manoeuvre_level_gets_more_gain(rig):
    """A frame between the manoeuvre level and the gate moves the estimate further than the
    plain filter would, and is counted."""
    outs = []
    for f in (TipFilter.from_rig(rig), old_filter(rig)):
        for k in range(100):
            f.fuse(N0 + k, np.array([0.0, 0.0, 200.0]), k / RATE)
        s = math.sqrt(f.position_sigma_mm(f.fused_time_s + 1 / RATE) ** 2
                      + rig.loop.measurement_noise_mm ** 2)
        z = np.array([4.2 * s, 0.0, 200.0])  # d = 4.2: above 3.5, inside the gate of 5
        assert f.fuse(N0 + 100, z, 100 / RATE) is FuseResult.ACCEPTED
        outs.append((f.fused_position[0], f.manoeuvres))
    (x_new, m_new), (x_old, m_old) = outs
    assert (m_new, m_old) == (1, 0)
    assert x_new > x_old


def test_bad_settings_refused(rig):
    with pytest.raises(TipFilterError, match="manoeuvre_sigma"):
        TipFilter(rig.loop, rig.tracker, rig.safety, manoeuvre_sigma=0.0)
    with pytest.raises(TipFilterError, match="manoeuvre_sigma"):
        TipFilter(rig.loop, rig.tracker, rig.safety, manoeuvre_sigma=math.nan)
    with pytest.raises(TipFilterError, match="max_tip_speed_mm_s"):
        TipFilter(rig.loop, rig.tracker, rig.safety, max_tip_speed_mm_s=-1.0)
    for bad in (-1.0, math.inf, math.nan):
        with pytest.raises(TipFilterError, match="manoeuvre_accel_mm_s2"):
            TipFilter(rig.loop, rig.tracker, rig.safety, manoeuvre_accel_mm_s2=bad)


def test_gate_widened_for_a_turn_not_for_an_outlier(rig):
    """A frame a little past the plain gate (d = 5.5) is a turn the tip can make: fused with
    the default filter, gated with the plain gate; 5 mm off is beyond any turn: gated."""
    def settled(**kw) -> TipFilter:
        f = TipFilter(rig.loop, rig.tracker, rig.safety, **kw)
        for k in range(100):
            f.fuse(N0 + k, np.array([0.0, 0.0, 200.0]), k / RATE)
        return f

    f = settled()
    s = math.sqrt(f.position_sigma_mm(f.fused_time_s + 1 / RATE) ** 2
                  + rig.loop.measurement_noise_mm ** 2)  # at frame 100's time
    turn = np.array([5.5 * s, 0.0, 200.0])
    assert settled().fuse(N0 + 100, turn, 100 / RATE) is FuseResult.ACCEPTED
    assert settled(manoeuvre_accel_mm_s2=0.0).fuse(N0 + 100, turn, 100 / RATE) \
        is FuseResult.GATED
    far = np.array([5.0, 0.0, 200.0])
    assert settled().fuse(N0 + 100, far, 100 / RATE) is FuseResult.GATED


def test_manoeuvre_and_jump_paths_allocate_nothing(rig):
    f = TipFilter.from_rig(rig)
    rng = np.random.default_rng(3)
    # frames of laps of the square with outliers and jumps; arrays made beforehand
    n = 6000
    frames = []
    for k in range(n):
        t = k / RATE
        z = square(t) + rng.normal(0.0, 0.25, 3)
        if k % 97 == 0:
            z[1] += 10.0  # single outlier
        if k % 331 in (0, 1):
            z[0] += 25.0  # a two-frame jump
        frames.append((N0 + k, z, t + 0.017, t + 0.02))
    it = iter(frames)

    def tick() -> None:
        frame, z, received, now = next(it)
        f.fuse(frame, z, received)
        f.predict(now)
        _ = f.lost

    growth, peak = tick_alloc_bytes(tick)  # 3000 warm-up + 2000 measured
    assert f.manoeuvres > 0 and f.jumps > 0 and f.gated > 0
    assert growth <= 64 and peak <= TICK_ALLOC_SLACK_BYTES, (growth, peak)
