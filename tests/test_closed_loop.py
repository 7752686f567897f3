"""Closed-loop mode in the loop and on the simulated plant.

* ``ControlLoop._command`` adds the corrector's correction to the model's cable lengths
  before the safety filter, logs it, and takes it back when the filter limits the command
  (drives and tracker are stand-ins: the unit is the loop's command step).
* On ``SimulatedRig`` (drive dynamics, plant, tracker noise and latency, the project's
  tip filter and safety filter; ``benchmarks.feedback.SimBench``) the learned CCMINN's
  feed-forward, then the same with the corrector: the error must drop.
* ``tdcr run --closed-loop`` without a forward model is refused before anything starts.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from benchmarks.feedback import SimBench, fit_fkm_on_six_circles, learned_ccminn, scripted_inverse
from controller.loop.control_loop import ControlLoop
from controller.loop.feedback import FeedbackCorrector
from controller.loop.tip_filter import Registration
from controller.modes import Mode
from controller.records.run_log import RunLog, read_run_log
from controller.trajectories import make_trajectory
from tests.test_feedback import ConstantJacobian

# one worker runs this module: its module fixture is set up once (pytest-xdist, loadgroup)
pytestmark = pytest.mark.xdist_group("closed_loop")

S = 200.0
FF_LENGTHS = np.array([S - 2.0, S + 1.0, S + 2.0, S - 1.0])  # the model's output (mm)


class _Drives:
    def __init__(self, position_mm: np.ndarray) -> None:
        self.position_mm = np.asarray(position_mm, dtype=float).copy()


def _loop(rig, drives_at: np.ndarray, corrector, run_log=None) -> ControlLoop:
    def model(x: torch.Tensor) -> torch.Tensor:
        return torch.tensor(FF_LENGTHS[None, :], dtype=torch.float32)

    loop = ControlLoop(rig, _Drives(drives_at), None, model, np.zeros(1), np.zeros(4),
                       Registration.identity(), make_trajectory("circle"), 1,
                       run_log=run_log, corrector=corrector)
    loop.filter.fuse(100, np.array([20.0, 0.0, 195.0]), 1.0)  # the tip, 5 mm short in x
    loop.filter.predict(1.0)
    loop._xy[:] = (25.0, 0.0)
    return loop


def _corrector(rig, **cfg) -> FeedbackCorrector:
    return FeedbackCorrector(ConstantJacobian(), dataclasses.replace(rig.feedback, **cfg),
                             rig.loop.rate_hz)


def test_command_carries_the_correction_and_logs_it(rig, tmp_path):
    ff_cmd = S - FF_LENGTHS  # p = zero + s - l, zero = 0
    run_log = RunLog(tmp_path / "run_log.csv")
    c = _corrector(rig)
    loop = _loop(rig, ff_cmd, c, run_log)
    for k in range(20):
        loop._command(1.0 + k * loop.cycle_s)
    loop._log(0.0, 0.0)
    run_log.close()
    dl = c.correction_mm
    assert dl[0] < -1e-3 and dl[2] == -dl[0]  # tendon 1 pulled in (towards +x), 3 released
    np.testing.assert_allclose(loop.safety.setpoint, S - (FF_LENGTHS + dl), atol=1e-12)
    row = read_run_log(tmp_path / "run_log.csv")
    np.testing.assert_allclose([row[f"corr_l{i}_mm"][0] for i in (1, 2, 3, 4)], dl,
                               atol=1e-4)


def test_limited_commands_do_not_wind_up_and_learning_can_opt_out(rig):
    # the drives stand far from the command: the safety filter rate-limits every tick
    c = _corrector(rig)
    loop = _loop(rig, np.zeros(4), c)
    for k in range(50):
        loop._command(1.0 + k * loop.cycle_s)
    np.testing.assert_array_equal(c.correction_mm, np.zeros(4))
    # every tick that integrated was taken back (the one frame goes stale after a few ticks)
    assert c.counts["undone"] == c.counts["integrating"] > 3
    # in learning mode with in_learning = false the corrector is not used
    rig_off = rig.replace(feedback=dataclasses.replace(rig.feedback, in_learning=False))
    c2 = _corrector(rig_off)
    loop2 = _loop(rig_off, S - FF_LENGTHS, c2)
    loop2.mode = Mode.LEARNING
    for k in range(20):
        loop2._command(1.0 + k * loop2.cycle_s)
    np.testing.assert_array_equal(c2.correction_mm, np.zeros(4))
    np.testing.assert_allclose(loop2.safety.setpoint, S - FF_LENGTHS, atol=1e-12)


@pytest.fixture(scope="module")
def learned(rig):
    """A CCMINN learned online on the in-process rig, and the bench it is on."""
    torch.set_num_threads(1)
    bench = SimBench(rig, make_trajectory("circle", loop_period_s=8.0))
    model, errs = learned_ccminn(rig, bench, 5)
    return bench, scripted_inverse(model), errs


def test_feedback_reduces_the_error_of_the_learned_feed_forward(rig, learned):
    bench, inverse, learning = learned
    assert learning.mvdpe_mm[0] > 10.0 and learning.mvdpe_mm[-1] < 2.0  # it learned
    fkm = fit_fkm_on_six_circles(rig, samples=600, epochs=60, hidden=16)
    ff = bench.run(inverse, 1)
    corrector = FeedbackCorrector.from_rig(rig, fkm)
    fb = bench.run(inverse, 2, corrector)
    assert fb.mvdpe_mm[-1] < 0.6 * ff.mvdpe_mm[-1], (ff.mvdpe_mm, fb.mvdpe_mm)
    assert fb.true_mvdpe_mm[-1] < 0.6 * ff.true_mvdpe_mm[-1]
    assert fb.mvdpe_mm[-1] < 0.6  # the goal is 0.5 mm; the filter's noise is in this figure
    assert corrector.counts["integrating"] > 0 and corrector.counts["saturated"] == 0


def test_closed_loop_needs_a_forward_model(tmp_path, capsys):
    from tdcr.run_args import main

    code = main(["--calibrate", "--closed-loop", "--out", str(tmp_path / "a"), "--quiet"])
    assert code == 2
    assert "--closed-loop needs --fkm FILE" in capsys.readouterr().err
    code = main(["--calibrate", "--closed-loop", "--fkm", str(tmp_path / "none.safetensors"),
                 "--out", str(tmp_path / "b"), "--quiet"])
    assert code == 2
    assert "cannot read weights file" in capsys.readouterr().err
    code = main(["--calibrate", "--fkm", str(tmp_path / "none.safetensors"),
                 "--out", str(tmp_path / "c"), "--quiet"])
    assert code == 2
    assert "--fkm is only used with --closed-loop" in capsys.readouterr().err


def test_the_loop_gives_the_corrector_its_trajectory_time(rig):
    """The corrector learns the repeating error by trajectory time: the loop sets the period
    and passes the time of each tick; the approach (no trajectory time yet) teaches nothing."""
    c = _corrector(rig, repeat=True)
    loop = _loop(rig, S - FF_LENGTHS, c)
    assert c.memory is not None and c.memory.period_s == loop.traj.loop_period_s
    tip = np.array([20.0, 0.0, 195.0])

    def ticks(n: int, k0: int, traj_time: bool) -> None:
        for k in range(k0, k0 + n):
            now = 1.0 + k * loop.cycle_s
            loop.filter.fuse(100 + k, tip, now)  # a fresh frame every tick: never stale
            loop.filter.predict(now)
            if traj_time:
                loop._traj_t_s = (k - k0) * loop.cycle_s
            loop._command(now)

    ticks(100, 0, traj_time=False)  # the approach
    assert c.counts["integrating"] == 100 and c.memory.updates == 0 and c.memory._bin == -1
    ticks(round(1.0 * loop.rate_hz), 100, traj_time=True)
    assert c.memory.updates > 0 and c.counts["repeat_updates"] == c.memory.updates
