"""Persistent excitation (controller.learning.excitation) and the pool's pair lengths in the loop.

* The path normals of the trajectories are unit vectors across the path.
* The amplitude follows the model's own miss: zero up to ``above_mm``, then gain x miss, capped;
  ``apply`` moves the desired point along the normal by a sine of that amplitude, about a
  centre ``aim`` x the mean signed miss back from the path (capped), so that the tip's band is
  centred on the path. An aim shown to work follows the miss's trend, up to its own cap, and
  stops the sweep; one that then takes the tip off is stopped and the sweep resumes.
* ``ControlLoop._send`` gives the pool the setpoints it sent (``pair_lengths = "command"``) or
  leaves the pool to the encoders (``"encoder"``).
* ``ControlLoop._command`` follows the path on a tick whose swept point would take the model
  beyond the travel (a hold there, 25 in a row, stopped the demo's run), and calls the model
  once on a tick whose swept point is fine.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from controller.learning.excitation import (
    AIM_JUDGED_AFTER,
    AIM_SHOWN_BELOW,
    AIM_WORKS_BELOW,
    WINDOW,
    Excitation,
    path_normals,
)
from controller.loop.control_loop import ControlLoop
from controller.loop.tip_filter import Registration
from controller.rig_config import load_rig
from controller.trajectories import make_trajectory


@pytest.mark.parametrize("name", ["circle", "rectangle", "triangle"])
def test_normals_are_unit_and_across_the_path(name):
    traj = make_trajectory(name)
    n = path_normals(traj.points)
    assert np.allclose(np.hypot(n[:, 0], n[:, 1]), 1.0)
    tangent = np.roll(traj.points, -1, axis=0) - np.roll(traj.points, 1, axis=0)
    assert np.allclose(np.sum(n * tangent, axis=1), 0.0, atol=1e-9)
    if name == "circle":  # across a circle is radial
        radial = traj.points / np.hypot(traj.points[:, :1], traj.points[:, 1:])
        assert np.allclose(np.abs(np.sum(n * radial, axis=1)), 1.0)


def _excitation(**kw) -> Excitation:
    cfg = {"gain": 1.0, "above_mm": 4.0, "max_mm": 15.0, "period_s": 1.0} | kw
    return Excitation(make_trajectory("circle", loop_period_s=10.0), **cfg)


def test_amplitude_follows_the_miss_above_the_threshold_and_is_capped():
    ex = _excitation()
    for _ in range(WINDOW):
        ex.record_miss(0.0, 0.0, 3.0, 0.0, 3.0, 0.0)  # 3 mm: below 4 mm, nothing
    assert ex.amplitude_mm == 0.0
    for _ in range(WINDOW):
        ex.record_miss(0.0, 0.0, 0.0, 8.0, 0.0, 8.0)  # 8 mm: gain x miss
    assert ex.amplitude_mm == pytest.approx(8.0)
    for _ in range(WINDOW):
        ex.record_miss(0.0, 0.0, 30.0, 0.0, 30.0, 0.0)  # capped
    assert ex.amplitude_mm == pytest.approx(15.0)
    ex.reset()
    assert ex.amplitude_mm == 0.0


def test_apply_moves_the_point_along_the_normal_by_the_sine():
    ex = _excitation(gain=0.5)
    for _ in range(WINDOW):
        ex.record_miss(0.0, 0.0, 20.0, 0.0, 20.0, 0.0)  # amplitude 10 mm
    traj = make_trajectory("circle", loop_period_s=10.0)
    t = 0.25  # a quarter period: the full amplitude; point 2 of the circle
    xy = traj.position_at(t).copy()
    before = xy.copy()
    ex.apply(t, xy)
    k = int(t / traj.sample_period_s)
    assert np.allclose(xy - before, 10.0 * math.sin(2 * math.pi * t) * path_normals(
        traj.points)[k])
    off = _excitation(gain=0.0)
    assert not off.enabled
    xy2 = before.copy()
    off.apply(t, xy2)
    assert np.array_equal(xy2, before)


def test_aim_centres_the_sweep_back_by_the_mean_signed_miss():
    traj = make_trajectory("circle", loop_period_s=10.0)
    ex = _excitation(gain=0.5, aim=1.0)
    for _ in range(WINDOW):  # the tip lands 12 mm short in x, 5 mm over in y of the setpoint
        ex.record_miss(-12.0, 5.0, 0.0, 0.0, 0.0, 0.0)
    assert (ex.aim_x_mm, ex.aim_y_mm) == pytest.approx((12.0, -5.0))
    t = 0.5  # the sine's zero: the point moves by the aim alone
    xy = traj.position_at(t).copy()
    before = xy.copy()
    ex.apply(t, xy)
    assert np.allclose(xy - before, (12.0, -5.0))
    big = _excitation(aim=1.0, max_mm=10.0)
    for _ in range(WINDOW):
        big.record_miss(0.0, -30.0, 0.0, 0.0, 0.0, 0.0)
    assert (big.aim_x_mm, big.aim_y_mm) == pytest.approx((0.0, 10.0))  # capped at max_mm
    for _ in range(WINDOW):
        big.record_miss(0.0, -2.0, 0.0, 0.0, 0.0, 0.0)  # within above_mm: neither sweep nor aim
    assert (big.amplitude_mm, big.aim_x_mm, big.aim_y_mm) == (0.0, 0.0, 0.0)
    none = _excitation(aim=0.0)
    for _ in range(WINDOW):
        none.record_miss(-12.0, 5.0, 0.0, 0.0, 0.0, 0.0)
    assert (none.aim_x_mm, none.aim_y_mm) == (0.0, 0.0)


def test_an_aim_that_takes_the_tip_farther_off_is_stopped_for_the_model():
    """Aimed, the tip should land near the path: while it does the aim stays; once the tip's
    distance to the path exceeds AIM_WORKS_BELOW x the model's miss (judged after
    AIM_JUDGED_AFTER aimed points) the aim stops until new weights, and the sweep goes on."""
    good = _excitation(gain=0.1, aim=1.0, max_mm=40.0)
    for _ in range(3 * AIM_JUDGED_AFTER):  # miss 12 mm, tip 2 mm from the path: working
        good.record_miss(0.0, 0.0, 12.0, 0.0, 2.0, 0.0)
    assert good.aim_stops == 0 and good.aim_x_mm == pytest.approx(12.0)
    bad = _excitation(gain=0.1, aim=1.0, max_mm=40.0)
    far = 12.0 * AIM_WORKS_BELOW + 1.0  # the tip that far from the path
    for k in range(3 * AIM_JUDGED_AFTER):
        bad.record_miss(0.0, 0.0, 12.0, 0.0, far, 0.0)
        if k < AIM_JUDGED_AFTER:  # not judged yet (the tip on its way to the moved setpoint)
            assert bad.aim_x_mm == pytest.approx(12.0)
    assert bad.aim_stops == 1 and (bad.aim_x_mm, bad.aim_y_mm) == (0.0, 0.0)
    assert bad.amplitude_mm == pytest.approx(1.2)  # the sweep goes on
    bad.reset()  # new weights: aimed again
    for _ in range(WINDOW):
        bad.record_miss(0.0, 0.0, 12.0, 0.0, 2.0, 0.0)
    assert bad.aim_x_mm == pytest.approx(12.0)


def _show_aim(ex: Excitation, miss_mm: float) -> None:
    """Points with the tip ``miss_mm`` short in x of its setpoint and 1 mm from the path, until
    the aim is shown to work."""
    for _ in range(AIM_JUDGED_AFTER + 2):
        ex.record_miss(0.0, 0.0, miss_mm, 0.0, 1.0, 0.0)


def test_a_shown_aim_follows_a_turning_miss_up_to_its_own_cap_and_stops_the_sweep():
    """Unproven, the aim is the window's mean, capped at max_mm, and the sweep runs; once the
    tip has stayed near the path for AIM_JUDGED_AFTER aimed points, the aim is the window's
    trend one point ahead (no lag on a miss that turns along the path), capped at aim_max_mm,
    and nothing is swept."""
    ex = _excitation(gain=0.1, aim=1.0, max_mm=40.0, aim_max_mm=60.0)
    for _ in range(3):
        ex.record_miss(0.0, 0.0, 50.0, 0.0, 1.0, 0.0)
    assert not ex.aim_shown
    assert ex.aim_x_mm == pytest.approx(40.0)  # unproven: max_mm
    assert ex.sweep_mm == pytest.approx(5.0)  # gain x miss
    _show_aim(ex, 50.0)
    assert ex.aim_shown and ex.aims_shown == 1 and ex.aim_stops == 0
    assert ex.aim_x_mm == pytest.approx(50.0)  # shown: aim_max_mm allows the whole miss
    assert ex.sweep_mm == 0.0 and ex.amplitude_mm == pytest.approx(5.0)  # excited, unswept
    traj = make_trajectory("circle", loop_period_s=10.0)
    t = 0.25  # the sine's crest: a sweep would show here
    xy = traj.position_at(t).copy()
    before = xy.copy()
    ex.apply(t, xy)
    assert np.allclose(xy - before, (50.0, 0.0))
    # the miss grows by 1 mm a point: the trend expects the next one, the mean lags by 3
    for j in range(WINDOW):
        ex.record_miss(0.0, 0.0, 20.0 + j, 0.0, 1.0, 0.0)
    newest = 20.0 + WINDOW - 1
    assert ex.aim_x_mm == pytest.approx(newest + 1.0)
    assert ex.aim_x_mm - (newest - 0.5 * (WINDOW - 1)) == pytest.approx(0.5 * (WINDOW + 1))
    big = _excitation(gain=0.1, aim=1.0, max_mm=40.0, aim_max_mm=60.0)
    _show_aim(big, 90.0)
    assert big.aim_x_mm == pytest.approx(60.0)  # capped at aim_max_mm
    ex.reset()  # new weights: unproven again
    assert not ex.aim_shown
    ex.record_miss(0.0, 0.0, 12.0, 0.0, 1.0, 0.0)
    assert ex.sweep_mm == pytest.approx(1.2) and ex.aims_shown == 1


def test_an_aim_that_lands_the_tip_only_halfway_is_kept_but_not_shown():
    """Between AIM_SHOWN_BELOW and AIM_WORKS_BELOW (a de novo model on the default 20 s loop:
    0.48) the aim goes on as unproven: the window's mean, max_mm, and the sweep. Shown there,
    the trend and no sweep took that run's second loop from 6 to 52 mm off the path."""
    ex = _excitation(gain=0.1, aim=1.0, max_mm=40.0, aim_max_mm=60.0)
    half = 0.5 * (AIM_SHOWN_BELOW + AIM_WORKS_BELOW)
    for _ in range(3 * AIM_JUDGED_AFTER):
        ex.record_miss(0.0, 0.0, 50.0, 0.0, half * 50.0, 0.0)
    assert not ex.aim_shown and ex.aims_shown == 0 and ex.aim_stops == 0
    assert ex.aim_x_mm == pytest.approx(40.0) and ex.sweep_mm == pytest.approx(5.0)


def test_a_shown_aim_that_stops_working_is_stopped_and_the_sweep_resumes():
    ex = _excitation(gain=0.1, aim=1.0, max_mm=40.0, aim_max_mm=60.0)
    _show_aim(ex, 12.0)
    assert ex.aim_shown and ex.sweep_mm == 0.0
    far = 12.0 * AIM_WORKS_BELOW + 1.0
    for _ in range(WINDOW):
        ex.record_miss(0.0, 0.0, 12.0, 0.0, far, 0.0)
    assert ex.aim_stops == 1 and (ex.aim_x_mm, ex.aim_y_mm) == (0.0, 0.0)
    assert ex.sweep_mm == pytest.approx(1.2)


def test_bad_settings_are_named():
    with pytest.raises(ValueError, match="period"):
        _excitation(period_s=0.0)
    with pytest.raises(ValueError, match="aim"):
        _excitation(aim=-1.0)
    with pytest.raises(ValueError, match="aim max"):
        _excitation(aim_max_mm=-1.0)


class _Drives:
    def __init__(self, position_mm: np.ndarray) -> None:
        self.position_mm = np.asarray(position_mm, dtype=float).copy()
        self.sent: list[np.ndarray] = []

    def tick(self, targets_mm) -> None:
        self.sent.append(np.array(targets_mm, dtype=float))


def _loop(pair_lengths: str) -> ControlLoop:
    rig = load_rig()
    rig = dataclasses.replace(rig, learning=dataclasses.replace(rig.learning,
                                                                pair_lengths=pair_lengths))

    def model(x: torch.Tensor) -> torch.Tensor:
        return torch.full((1, 4), 200.0)

    return ControlLoop(rig, _Drives(np.array([1.0, 2.0, 3.0, 4.0])), None, model, np.zeros(1),
                       np.zeros(4), Registration.identity(), make_trajectory("circle"), 1)


@pytest.mark.parametrize("pair_lengths", ["command", "encoder"])
def test_the_pool_takes_the_setpoints_sent_or_the_encoders(pair_lengths):
    loop = _loop(pair_lengths)
    loop.safety.setpoint[:] = (0.5, -0.5, 0.25, -0.25)
    loop._send(1.0)
    assert np.array_equal(loop.drives.sent[-1], loop.safety.setpoint)
    got = np.empty(4)
    if pair_lengths == "command":
        assert loop.pool.positions.at(1.0, got)
        assert np.array_equal(got, loop.safety.setpoint)
    else:  # the encoders come through _read_inputs, not the send
        assert not loop.pool.positions.at(1.0, got)


def _travel_loop():
    """A loop whose model pulls tendon 1 in by x / 2 (mm): beyond the 25 mm travel past
    x = 50 mm."""
    rig = load_rig()
    calls = []

    def model(x: torch.Tensor) -> torch.Tensor:
        calls.append(float(x[0, 0]))
        out = torch.full((1, 4), 200.0)
        out[0, 0] -= 0.5 * x[0, 0]
        return out

    loop = ControlLoop(rig, _Drives(np.zeros(4)), None, model, np.zeros(1), np.zeros(4),
                       Registration.identity(), make_trajectory("circle"), 1)
    loop._tracker_lost_since = None
    loop._excited = True
    loop._path_xy[:] = (40.0, 0.0)
    return loop, calls


@pytest.mark.parametrize("swept_x, dropped", [(45.0, 0), (60.0, 1)])
def test_a_swept_point_beyond_the_travel_is_not_commanded(swept_x, dropped):
    loop, calls = _travel_loop()
    loop._xy[:] = (swept_x, 0.0)
    calls.clear()
    loop._command(1.0)
    assert loop.excitation.dropped_ticks == dropped
    assert loop.safety.hold_streak == 0  # not held: the run goes on
    assert loop._xy[0] == (40.0 if dropped else swept_x)  # what was commanded (and logged)
    assert calls == ([60.0, 40.0] if dropped else [45.0])  # one model call when it fits
