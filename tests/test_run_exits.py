"""Every way a run ends goes through the one stop path (issue 19, defects 1-5): an exception in
the cycle, a signal before the loop runs, a second tool in view, a hung learner, and the
learner's travel check against the zero the loop commands from. End to end against
``tdcr sim --lockstep`` unless the defect is one function's. The second tool (defect 3) is
in view in both runs of tests/test_run.py's repeatability test (their truth log says the
loop follows the robot's tip)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _sim import ROOT, child_env, start_run
from test_run import LOOP_S, _finish, _log_intact, _sim, _start_run, _summary, _wait_run_time
from test_run import calibration_file as calibration_file

from controller.learning.learner import PROCESS_NAME
from controller.learning.online_training import TrainerSpec, travel_violation
from controller.records.run_log import read_run_log
from controller.rig_config import load_rig
from simulator.sim_process import SimProcess
from tdcr.exit_status import EXIT_CRASH, EXIT_OK, EXIT_OPERATOR_STOP

pytestmark = pytest.mark.slow


def _learner_pid(proc: subprocess.Popen, timeout_s: float = 30.0) -> int:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        found = subprocess.run(["pgrep", "-x", "-P", str(proc.pid), PROCESS_NAME],
                               capture_output=True, text=True).stdout.split()
        if found:
            return int(found[0])
        time.sleep(0.1)
    raise AssertionError("no learner process found")


def test_a_pulled_tracker_cable_is_reopened_and_an_exception_stops_safely(calibration_file,
                                                                           tmp_path):
    """The tracker's serial line goes away (``unplug``: its pty closed, as a pulled USB cable
    does) and comes back at a new pty behind the same link (``replug``, as udev's by-id link):
    the loop holds, re-opens it off the cycle and tracks on. Then defect 1: an exception raised
    in the cycle (a bug planted by benchmarks.fault_hooks) still ramps and disables, flushes
    the logs, writes summary.json naming the error, and exits 1."""
    out = tmp_path / "run"
    link = tmp_path / "tracker"
    with SimProcess("--lockstep", "--pty-link", str(link)) as sp:
        # lockstep runs several times faster than real time: the planted bug comes late
        # enough in the run that the re-opening (about a second of wall time) is done. At the
        # shipped 250 Hz, not the lockstep tests' 100 Hz: there the run's 10 s of tracker_lost_s
        # passed in ~2 s of wall time on a loaded machine, before the re-opening. The re-opening
        # runs on the wall clock, the hold's stop on the run's: on a quiet machine 10 s of
        # lockstep time passed in 1.26 s, and the port came back 0.03 s after the stop. The
        # hold may last 60 s here (7 s of wall time at that pace); the stop itself: test_run's
        # test_a_marker_hidden_past_the_hold_limit_stops_the_run
        cmd = [sys.executable, "-m", "benchmarks.fault_hooks", "raise-in-cycle", "22.0", "--",
               "--calibration", str(calibration_file), "--loop-period-s", str(LOOP_S),
               "--loops", "7", "--no-learning", "--bus", sp.bus, "--tracker-port", str(link),
               "--set", "safety.tracker_lost_stop_s=60", "--lockstep", "--quiet",
               "--out", str(out)]
        proc = subprocess.Popen(cmd, cwd=ROOT, env=child_env(), stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        _wait_run_time(out, proc, 2.0)
        assert sp.command("unplug").startswith("OK")
        time.sleep(0.3)
        assert sp.command("replug").startswith("OK replug pty=")
        code, _, err = _finish(proc)
    assert code == EXIT_CRASH, err[-3000:]
    assert "tracker line lost" in err and "tracker line back" in err
    s = _summary(out)
    assert s["tracker"]["line_lost"] == 1 and s["tracker"]["reopened"] == 1, s["tracker"]
    assert "Traceback" in err  # the traceback is logged ...
    assert s["stop"]["reason"] == "CRASH", s["stop"]  # ... and the run ended through its stop
    assert s["phase"] == "loop" and "in the cycle" in s["stop"]["detail"], s["stop"]
    assert "planted" in s["stop"]["detail"]
    assert "ramp to straight failed" not in err  # the tick it broke off was closed first
    data = _log_intact(out)
    # tracked again after the re-opening: frames measured between the replug and the crash
    back = np.isfinite(data["measured_x_mm"]) & (data["traj_t_s"] > 20.0)
    assert back.sum() > 100, back.sum()
    ramp = np.isnan(data["traj_t_s"]) & (data["t_s"] > 5.0)
    assert ramp.sum() >= load_rig().safety.stop_ramp_s * load_rig().loop.rate_hz
    assert s["can_log"] and s["can_log"]["dropped"] == 0, s["can_log"]


def test_sigterm_during_calibration_disables_the_drives_and_writes_the_summary(tmp_path):
    """Defect 2: the signal handlers are there from the start of the run: a SIGTERM while
    ``--calibrate`` zeroes the tendons stops it, disables the drives, and says so (exit 4)."""
    out = tmp_path / "run"
    with SimProcess("--lockstep") as sp:
        proc = start_run(sp, out, "--calibrate", "--loops", "2", "--loop-period-s", str(LOOP_S))
        can_log = out / "can.log"
        deadline = time.monotonic() + 120.0
        # bring-up is a few hundred frames; zeroing sends a SYNC and RPDOs every tick
        while not (can_log.exists() and can_log.stat().st_size > 400_000):
            assert proc.poll() is None, proc.communicate()[1][-3000:]
            assert time.monotonic() < deadline, "the calibration did not start"
            time.sleep(0.1)
        proc.send_signal(signal.SIGTERM)
        code, _, err = _finish(proc)
    assert code == EXIT_OPERATOR_STOP, err[-3000:]
    s = _summary(out)
    assert s["stop"]["reason"] == "SIGTERM" and s["phase"] == "calibration", s
    assert "disabled" in err
    assert not (out / "calibration.json").exists()
    assert not (out / "run_log.csv").exists()  # the loop never ran


def test_the_supervisor_restarts_a_dead_learner_then_kills_a_hung_one_within_its_budget(
        calibration_file, fast_rig, tmp_path):
    """Defect 4: the learner supervised from outside the cycle. Killed, it is restarted (the
    run learns on); the restarted one stopped by SIGSTOP keeps its process but not its
    heartbeat: hung, and with the budget of one restart spent, learning is switched off and the
    run goes on to its end in application mode, saying why."""
    out = tmp_path / "run"
    with _sim(fast_rig) as sp:
        proc = _start_run(sp, calibration_file, out, "--loops", "4",
                          "--set", "learning.learner_hung_s=1.0",
                          "--set", "learning.max_learner_restarts=1")
        _wait_run_time(out, proc, LOOP_S * 0.5)
        first = _learner_pid(proc)
        os.kill(first, signal.SIGKILL)
        deadline = time.monotonic() + 60.0
        second = first
        while second == first:  # the supervisor's restart
            assert time.monotonic() < deadline, "the learner was not restarted"
            time.sleep(0.2)
            second = _learner_pid(proc)
        # once the new learner's weights are in use it is running (not starting): stop it
        version = read_run_log(out / "run_log.csv")["weights_version"][-1]
        while read_run_log(out / "run_log.csv")["weights_version"][-1] <= version:
            assert time.monotonic() < deadline and proc.poll() is None, "no update came"
            time.sleep(0.2)
        os.kill(second, signal.SIGSTOP)
        code, _, err = _finish(proc)
    assert code == EXIT_OK, err[-3000:]
    s = _summary(out)
    kinds = [e["kind"] for e in s["learner"]["events"]]
    assert kinds == ["died", "restarted", "hung", "learning off"], s["learner"]
    assert "the learner exited" in err
    assert s["learner_restarts"] == 1 and "learning off" in s["learning_off"], s["learner"]
    assert s["stop"]["reason"] == "RUN_COMPLETE"
    assert s["loops"][-1]["mode_after"] == "APPLICATION"
    _log_intact(out)


def test_the_travel_check_counts_the_zero_the_loop_commands_from():
    """Defect 5: the loop commands p = zero + s - l; a candidate whose lengths are inside the
    travel as s - l but outside it once the zero is added is refused."""
    rig = load_rig()
    s = rig.robot.length_mm
    hi = rig.drives.position_max_mm
    zero = (6.0, 6.0, 6.0, 6.0)
    lengths = np.full((3, 4), s - (hi - 3.0))  # s - l = hi - 3 mm: inside without the zero
    assert travel_violation(lengths, TrainerSpec.from_rig(rig)) == ""
    why = travel_violation(lengths, TrainerSpec.from_rig(rig, zero_mm=zero))
    assert "outside the tendon limits" in why, why
    with pytest.raises(ValueError, match="zero_mm"):
        TrainerSpec.from_rig(rig, zero_mm=(0.0, float("nan"), 0.0, 0.0))


@pytest.fixture(autouse=True)
def _no_leftover_learners():
    yield
    # a SIGSTOPped learner its run failed to kill would linger, orphaned (other tests' learners
    # running alongside have their run as parent): make the failure visible
    left = subprocess.run(["pgrep", "-x", PROCESS_NAME], capture_output=True, text=True)
    for pid in left.stdout.split():
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] == "T" and fields[1] == "1":  # stopped, and its parent gone
            os.kill(int(pid), signal.SIGKILL)
            raise AssertionError(f"a stopped learner (pid {pid}) was left behind")

