"""Issue 20, part 3: a reference tool fixed to the robot's base. End to end on ``tdcr sim
--lockstep``: ``tdcr calibrate`` with ``[tracker] reference_rom``, then ``tdcr run`` on the
circle while the camera moves by 50 mm and 5 deg (``camera 50 0 0 5`` on the simulator's
stdin): with the reference the tip error does not change (tracker-measured and true, from the
simulator's truth log); without one the run notices the jump and stops, named. A calibration
made in the other frame is refused."""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest
from _sim import ROOT, child_env, lockstep_rig, start_run
from conftest import reference_rig_text
from test_run import _finish, _summary

from benchmarks.faults import _wait_traj
from controller.records.run_log import read_run_log
from controller.rig_config import default_rig_path, load_rig
from simulator.sim_process import SimProcess
from simulator.truth_log import (
    read_truth_log,
    true_tips_for_run_log,
    truth_figures,
    truth_rows_for_run_log,
)
from tdcr.exit_status import EXIT_BAD_INPUT, EXIT_OK, EXIT_SAFETY_STOP

pytestmark = pytest.mark.slow

LOOP_S = 4.0
MOVE = "camera 50 0 0 5"  # 50 mm along the camera's x, 5 deg about its viewing axis


def _points(data: dict, points: np.ndarray, xy: np.ndarray, loop: int) -> np.ndarray:
    """``xy`` (rows, 2) at the rows where loop ``loop`` (0-based) of the run measured its
    points (the first row whose trajectory clock reaches each point's time)."""
    n = len(points)
    due = (loop * n + np.arange(n)) * (LOOP_S / n)
    rows = np.searchsorted(data["traj_t_s"], due - 1e-9)
    return xy[rows]


def _traj_time_of(data: dict, truth: dict, rig, sim_t_s: float) -> float:
    """The run's trajectory clock at the first of its rows whose SYNC is at or past the
    simulator's time ``sim_t_s`` (rows matched to the truth log by their encoder counts)."""
    rows = truth_rows_for_run_log(data, truth, rig.drives.counts_per_mm)
    ok = (rows >= 0) & np.isfinite(data["traj_t_s"])
    at = np.flatnonzero(ok & (truth["t_s"][np.maximum(rows, 0)] >= sim_t_s - 1e-9))
    return float(data["traj_t_s"][at[0]]) if len(at) else math.nan


def test_with_a_reference_a_moved_camera_leaves_the_tip_error(ref_bundle, tmp_path):
    """4 loops of 4 s, feed-forward (no learning: every loop commands the same): the camera
    moves in loop 2, the reference is hidden for 1 s in loop 4, both scheduled in the
    simulator's time (``at T_S``), so they land at the same point of the run however fast
    the machine runs it. Loop 3 against loop 1: the tip error per loop (measured and true) and
    the mean shift of the tip at the points differ by far less than 0.5 mm; no jump; the
    hidden reference held the robot like a hidden tip marker and the run completed."""
    out = tmp_path / "run"
    truth_path = tmp_path / "truth.csv"
    rig_path = lockstep_rig(tmp_path / "rig.toml", ref_bundle["rig_path"])
    # the run's trajectory starts 0.4-1 s of simulated time after the simulator's (bring-up,
    # the ramp to the first point): 1.5 and 3.25 loops of the trajectory, give or take that
    t_move_sim, t_hide_sim = 1.5 * LOOP_S + 0.5, 3.25 * LOOP_S + 0.5
    with SimProcess("--lockstep", "--rig", str(rig_path), "--truth-log", str(truth_path)) as sp:
        for line in (f"at {t_move_sim} {MOVE}", f"at {t_hide_sim} hide-ref 1"):
            assert sp.command(line) == f"OK {line}"
        proc = start_run(sp, out, "--rig", str(rig_path), "--bundle", str(ref_bundle["root"]),
                         "--no-learning", "--loops", "4", "--loop-period-s", str(LOOP_S),
                         cwd=ref_bundle["cwd"])
        code, _, err = _finish(proc)
    assert code == EXIT_OK, err[-3000:]
    assert f"OK {MOVE}" in sp.stderr_text and "OK hide-ref 1" in sp.stderr_text
    s = _summary(out)
    assert s["stop"]["reason"] == "RUN_COMPLETE" and s["tracker_frame"] == "reference"
    rig = load_rig(rig_path)
    # no jump the size of the move (the frames after the hidden reference restart the filter
    # as after a hidden tip marker; the relative pose's noise, ~0.37 mm per axis here against
    # the filter's 0.25, may gate a frame and restart it by a few mm: no frame move)
    assert s["filter"]["max_jump_mm"] < rig.safety.frame_jump_stop_mm, s["filter"]
    assert s["tracker"]["reference_missing"] >= 50, s["tracker"]  # 1 s of 60 Hz frames
    assert "tracker lost" in err and "tracker back" in err
    loops = truth_figures(out, truth_path, rig)["loops"]
    before, after = loops[0], loops[2]
    assert abs(after["mvdpe_mm"] - before["mvdpe_mm"]) < 0.2, loops
    assert abs(after["true_mvdpe_mm"] - before["true_mvdpe_mm"]) < 0.2, loops
    data = read_run_log(out / "run_log.csv")
    truth = read_truth_log(truth_path)
    from controller.trajectories import summary_trajectory

    pts = summary_trajectory(s).points
    est = np.column_stack([data["filtered_x_mm"], data["filtered_y_mm"]])
    tips = true_tips_for_run_log(data, truth, rig.drives.counts_per_mm)
    shift = np.mean(_points(data, pts, est, 2) - _points(data, pts, est, 0), axis=0)
    true_shift = np.nanmean(_points(data, pts, tips[:, :2], 2)
                            - _points(data, pts, tips[:, :2], 0), axis=0)
    assert np.linalg.norm(shift) < 0.2, shift
    assert np.linalg.norm(true_shift) < 0.2, true_shift
    # the move fell in loop 2, between the loops compared, and past loop 1's first half a
    # loop earlier (the frames after it are compared with the same time a loop before, and
    # in its first quarter the tip still settles); the hide in loop 4
    t_move = _traj_time_of(data, truth, rig, t_move_sim)
    assert 1.25 * LOOP_S < t_move < 2.0 * LOOP_S, t_move
    assert 3.0 * LOOP_S < _traj_time_of(data, truth, rig, t_hide_sim) < 3.75 * LOOP_S
    # the frames themselves did not move: in the 0.5 s after the move the measured tip is
    # where it was at the same trajectory time a loop earlier (the same commands); the median
    # of the frames, since a tracker outlier among the ~30 moved their mean by 0.53 mm once
    # (without the reference the move puts the tip ~50 mm off)
    meas = np.column_stack([data[f"measured_{a}_mm"] for a in "xyz"])
    clock = data["traj_t_s"]
    after = np.flatnonzero((clock >= t_move) & (clock < t_move + 0.5))
    earlier = np.searchsorted(clock, clock[after] - LOOP_S)
    diff = np.nanmedian(meas[after] - meas[earlier], axis=0)
    assert np.linalg.norm(diff) < 0.5, diff


def test_without_a_reference_a_moved_camera_stops_the_run(sim_bundle, tmp_path):
    """The same move without a reference tool: the measured tip jumps ~50 mm, the filter
    confirms the jump in three frames and the loop stops on it (TRACKER_FRAME_MOVED: ramp to
    straight, disable, exit 3), saying the robot must be re-registered."""
    out = tmp_path / "run"
    rig_path = lockstep_rig(tmp_path / "rig.toml", sim_bundle["rig_path"])
    truth_path = tmp_path / "truth.csv"
    t_move_sim = 0.5 * LOOP_S + 0.5  # half a loop into the run (simulated time, as above)
    with SimProcess("--lockstep", "--rig", str(rig_path), "--truth-log", str(truth_path)) as sp:
        assert sp.command(f"at {t_move_sim} {MOVE}") == f"OK at {t_move_sim} {MOVE}"
        proc = start_run(sp, out, "--rig", str(rig_path), "--bundle", str(sim_bundle["root"]),
                         "--no-learning", "--loops", "2", "--loop-period-s", str(LOOP_S),
                         cwd=sim_bundle["cwd"])
        code, _, err = _finish(proc)
        status = sp.command("status")
    assert code == EXIT_SAFETY_STOP, err[-3000:]
    s = _summary(out)
    assert s["stop"]["reason"] == "TRACKER_FRAME_MOVED" and s["stop"]["action"] == "RAMP"
    assert "re-register" in s["stop"]["detail"] and "reference_rom" in s["stop"]["detail"]
    assert s["filter"]["jumps"] == 1 and s["filter"]["max_jump_mm"] > 40.0, s["filter"]
    assert "OPERATION_ENABLED" not in status
    data = read_run_log(out / "run_log.csv")
    clock = data["traj_t_s"]
    meas = np.column_stack([data[f"measured_{a}_mm"] for a in "xyz"])
    est = np.column_stack([data[f"filtered_{a}_mm"] for a in "xyz"])
    with np.errstate(invalid="ignore"):
        moved = np.flatnonzero(np.linalg.norm(meas - est, axis=1) > 20.0)
    assert len(moved) and moved[0] > 0, "no frame of the moved camera in the run log"
    # the loop stopped at the jump's third frame (50 ms after the first; a tick more for the
    # reply's pipeline): its last trajectory row is within a tenth of a second of the first
    # moved frame, and the estimate never took a moved frame
    last = np.flatnonzero(np.isfinite(clock))[-1]
    assert clock[last] - clock[moved[0]] < 0.1, (clock[moved[0]], clock[last])
    assert np.all(np.linalg.norm(np.diff(est[:last + 1], axis=0), axis=1) < 10.0)
    t_move = _traj_time_of(data, read_truth_log(truth_path), load_rig(rig_path), t_move_sim)
    assert 0.25 * LOOP_S < t_move <= clock[moved[0]] < 0.75 * LOOP_S, (t_move, clock[moved[0]])
    assert "tdcr run: safety stop: tracker frame moved" in err


def test_a_calibration_made_in_the_other_frame_is_refused(sim_bundle, ref_bundle, tmp_path):
    """A rig file with a reference tool and a calibration made without one (its registration
    maps the tracker frame), and the other way round: refused before anything starts. The
    reference calibration says which frame it registered."""
    bundle = ref_bundle["root"] / "current"
    assert json.loads((bundle / "calibration.json").read_text())["registration_frame"] \
        == "reference"
    assert json.loads((bundle / "summary.json").read_text())["registration_frame"] == "reference"
    plain = tmp_path / "plain.toml"
    shutil.copyfile(default_rig_path(), plain)
    ref = tmp_path / "ref.toml"
    ref.write_text(reference_rig_text())
    for rig_path, root, says in ((ref, sim_bundle["root"], "made without a reference tool"),
                                 (plain, ref_bundle["root"], "made with a reference tool")):
        out = tmp_path / f"run-{rig_path.stem}"
        cmd = [sys.executable, "-m", "tdcr.cli", "run", "--rig", str(rig_path), "--bundle",
               str(root), "--quiet", "--out", str(out)]
        proc = subprocess.run(cmd, cwd=ROOT, env=child_env(), capture_output=True, text=True,
                              timeout=120)
        assert proc.returncode == EXIT_BAD_INPUT, proc.stderr[-2000:]
        assert says in proc.stderr and "calibrate again" in proc.stderr
        s = _summary(out)
        assert s["stop"]["reason"] == "BAD_INPUT" and s["phase"] == "set-up"


@pytest.mark.realtime
def test_in_real_time_a_moved_camera_with_a_reference_changes_nothing(ref_bundle, tmp_path):
    """The same against a real-time ``tdcr sim`` (nothing waits for the controller): 2 loops,
    the camera moved in the first; the run completes, no jump of the move's size, loop 2's tip
    error within 0.5 mm of loop 1's (measured and true)."""
    from test_realtime_e2e import QUICK, _skip_while_stolen

    _skip_while_stolen()
    text = ref_bundle["rig_path"].read_text()
    for key in ("tpdo_timeout_cycles", "heartbeat_timeout_cycles"):
        text, n = re.subn(rf"(?m)^{key} = \S+", f"{key} = {QUICK[key]}", text)
        assert n == 1, key
    rig_path = tmp_path / "rt_rig.toml"
    rig_path.write_text(text)
    out, truth = tmp_path / "run", tmp_path / "truth.csv"
    with SimProcess("--rig", str(rig_path), "--truth-log", str(truth)) as sp:
        proc = subprocess.Popen(
            [sys.executable, "-m", "tdcr.cli", "run", "--rig", str(rig_path), "--bundle",
             str(ref_bundle["root"]), "--no-learning", "--loops", "2", "--loop-period-s",
             str(LOOP_S), "--bus", sp.bus, "--tracker-port", sp.pty, "--quiet", "--out",
             str(out)], cwd=ref_bundle["cwd"], env=child_env(), stdout=subprocess.PIPE,
            stderr=subprocess.PIPE, text=True)
        try:
            assert math.isfinite(_wait_traj(out, proc, 0.5 * LOOP_S))
            assert sp.command(MOVE) == f"OK {MOVE}"
            code, _, err = _finish(proc, 120.0)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert code == EXIT_OK, err[-3000:]
    s = _summary(out)
    assert s["lockstep"] is False and s["stop"]["reason"] == "RUN_COMPLETE"
    assert s["filter"]["max_jump_mm"] < load_rig(rig_path).safety.frame_jump_stop_mm
    loops = truth_figures(out, truth, load_rig(rig_path))["loops"]
    assert abs(loops[1]["mvdpe_mm"] - loops[0]["mvdpe_mm"]) < 0.5, loops
    assert abs(loops[1]["true_mvdpe_mm"] - loops[0]["true_mvdpe_mm"]) < 0.5, loops
