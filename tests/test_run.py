"""``tdcr run`` end to end: controller, learner and ``tdcr sim --lockstep`` as separate processes.

The suite's one calibration is reused: the simulated rig starts in the same state every time,
so its zero and registration stay valid. The runs are at the lockstep tests' control rate
(``_sim.lockstep_rig``: 100 Hz, the simulator's and the controller's rig file alike).
"""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from _sim import start_run

from calibration.result import CalibrationResult
from controller.records.run_log import read_run_log
from controller.rig_config import load_rig
from controller.trajectories import make_trajectory
from simulator.sim_process import SimProcess, rig_on_sim

ROOT = Path(__file__).resolve().parents[1]
LOOP_S = 4.0  # short loops: the tests are about the framework, not accuracy
#: the simulator's time when the run's clock starts (bring-up and the ramp to the first point:
#: 1.0 s for these runs, the same in every lockstep run); a fault ``at`` a simulator time lands
#: this much earlier on the run's clock
SIM_LEAD_S = 1.0


@pytest.fixture(scope="module")
def calibration_file(sim_bundle) -> Path:
    """The zeroing and registration of the suite's one calibration of the default rig."""
    path = sim_bundle["root"] / "current" / "calibration.json"
    CalibrationResult.load(path, load_rig())  # the shipped rig's: tdcr run takes it as it is
    return path


def _sim(rig_path: Path, *args: str) -> SimProcess:
    """``tdcr sim --lockstep`` on the rig file ``rig_path`` (the fast_rig fixture's)."""
    return SimProcess("--lockstep", "--rig", str(rig_path), *args)


def _schedule(sp: SimProcess, *faults: tuple[float, str]) -> None:
    """Faults at times of the run's clock (s: the simulator's time less ``SIM_LEAD_S``), sent
    before the run starts so that they land at the same point of every run (``tdcr sim``'s
    ``at T_S``)."""
    for t_s, command in faults:
        line = f"at {t_s + SIM_LEAD_S:g} {command}"
        assert sp.command(line) == f"OK {line}"


def _start_run(sp: SimProcess, calibration: Path, out: Path, *extra: str) -> subprocess.Popen:
    """``tdcr run`` on the simulator's rig file with the suite's calibration."""
    return start_run(sp, out, "--calibration", str(calibration), "--loop-period-s", str(LOOP_S),
                     *extra)


def _wait_run_time(out: Path, proc: subprocess.Popen, t_s: float, timeout_s: float = 120.0):
    """Wait until the run log holds a row at run time >= t_s (flushed at least every 0.5 s)."""
    deadline = time.monotonic() + timeout_s
    log_path = out / "run_log.csv"
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        # the file may be caught between its creation and its header line: wait for that
        if log_path.exists() and b"\n" in log_path.read_bytes()[:4096]:
            data = read_run_log(log_path)
            if len(data["t_s"]) and data["t_s"][-1] >= t_s:
                return
        time.sleep(0.2)
    raise AssertionError(f"the run did not reach t = {t_s} s")


def _finish(proc: subprocess.Popen, timeout_s: float = 240.0) -> tuple[int, str, str]:
    out, err = proc.communicate(timeout=timeout_s)
    return proc.returncode, out, err


def _summary(out: Path) -> dict:
    import json

    return json.loads((out / "summary.json").read_text())


def _log_intact(out: Path) -> dict[str, np.ndarray]:
    data = read_run_log(out / "run_log.csv")
    t = data["t_s"]
    assert len(t) > 100 and np.all(np.diff(t) > 0)
    return data


def test_online_learning_reaches_application_mode(calibration_file, fast_rig, tmp_path):
    """Issue 5's end-to-end run: from the 100-sample pretrained CCMINN, online learning on the
    circle brings RMVDPE below 1 % and the controller switches to application mode."""
    out = tmp_path / "run"
    with _sim(fast_rig) as sp:
        # --stop-after-application 1: the run ends after the first loop on the frozen weights
        # (what the paper's protocol measures); --loops 5 stays the limit
        proc = _start_run(sp, calibration_file, out, "--loops", "5", "--loop-period-s", "10",
                          "--stop-after-application", "1")
        code, _, err = _finish(proc)
    assert code == 0, err[-3000:]
    s = _summary(out)
    assert s["stop"]["reason"] == "RUN_COMPLETE"
    loops = s["loops"]
    assert loops[0]["rmvdpe_pct"] > 5.0  # the pretrained model is far off on this rig
    assert s["application_mode_reached"]
    switched = next(r for r in loops if r["mode_after"] == "APPLICATION")
    assert switched["rmvdpe_pct"] < 1.0
    # it switches in loop 3 here; 5 loops leave room for another CPU's 4. One loop follows the
    # switch (the application loop), unless the switch came in the last loop the run allows
    assert len(loops) == min(switched["loop"] + 1, 5), [r["mode_after"] for r in loops]
    if len(loops) > switched["loop"]:
        assert loops[-1]["mode_before"] == "APPLICATION"
        assert "1 loop(s) in application mode done" in s["stop"]["text"], s["stop"]
    assert loops[-1]["rmvdpe_pct"] < 1.0  # and it stays there with the learned weights
    versions = [v["version"] for v in s["weights_versions"]]
    assert len(versions) >= switched["loop"] - 1 and versions == sorted(versions)
    log = _log_intact(out)
    assert (out / "weights_final.safetensors").exists()
    # learning.hold_for_update: each loop after the first learning one starts on the weights
    # its last pool made (the first application loop too), so a loop is measured on one model
    counts = s["learning_counts"]
    assert counts["holds"] == switched["loop"] and counts["held_s"] > 0  # and after the switch
    run = np.isfinite(log["traj_t_s"])  # the rows of the trajectory, not of the stop's ramp
    assert log["t_s"][run][-1] - log["traj_t_s"][run][-1] == pytest.approx(counts["held_s"],
                                                                           abs=1e-3)
    n, period = s["points_per_loop"], s["loop_period_s"]
    times = np.arange(len(loops) * n) * period / n
    rows = np.searchsorted(log["traj_t_s"], times + 1e-9) - 1
    per_loop = log["weights_version"][rows].reshape(len(loops), n)
    assert np.all(per_loop == per_loop[:, :1]), "a loop measured on two models"
    # the de novo first loop misses by far more than excitation_above_mm: it is excited, and
    # the loops near the threshold are not
    assert counts["excited_points"] > 0
    first = (log["traj_t_s"] >= 0) & (log["traj_t_s"] < period)
    last = log["traj_t_s"] >= (len(loops) - 1) * period
    traj = make_trajectory("circle", loop_period_s=period)
    off = [np.max(np.hypot(*(np.column_stack([log["desired_x_mm"][m], log["desired_y_mm"][m]])
                             - np.array([traj.position_at(t) for t in log["traj_t_s"][m]])).T))
           for m in (first, last)]
    assert off[0] > 2.0 and off[1] < 1e-3  # the log keeps 4 decimals
    # an excited loop never ends learning, and it reports the model's own miss beside the path's
    assert loops[0]["excited"] and loops[0]["mode_after"] == "LEARNING"
    assert not switched["excited"]
    assert loops[0]["model_mvdpe_mm"] != loops[0]["mvdpe_mm"]
    assert switched["model_mvdpe_mm"] == pytest.approx(switched["mvdpe_mm"])


def test_a_lockstep_run_is_repeatable_to_the_bit(calibration_file, fast_rig, tmp_path):
    """Lockstep runs do not depend on the machine's speed: the tracker answers before the next
    SYNC, a due current is waited for and the learner's weights come at a fixed simulated time
    after the pool, so two runs write the same run log, byte for byte, learning included.

    Both with a second tool in view (issue 19, defect 3): a tracked pointer on the bench, on
    the tracker's first port handle, is in every reply before the tip tool; the loop follows
    the tool whose ROM it loaded (the truth log says the estimate is on the robot's tip, not
    on the pointer 150 mm away)."""
    logs = []
    truth = tmp_path / "truth.csv"
    for name in ("a", "b"):
        out = tmp_path / name
        # the first simulator also writes its truth log (the run cannot see it, and does not
        # change: the logs are compared below)
        with _sim(fast_rig, "--second-tool",
                        *(("--truth-log", str(truth)) if name == "a" else ())) as sp:
            code, _, err = _finish(_start_run(sp, calibration_file, out, "--loops", "2"))
        assert code == 0, err[-3000:]
        assert _summary(out)["stop"]["reason"] == "RUN_COMPLETE"
        versions = _summary(out)["weights_versions"]
        assert versions, "no update was adopted: the test would not cover the learner"
        logs.append(((out / "run_log.csv").read_bytes(), versions))
    assert logs[0][1] == logs[1][1]
    assert logs[0][0] == logs[1][0]
    # joined with the truth log, the run log's filtered tip gives the summary's figures of
    # every loop (the sampling is the controller's), and the true tip its own, close by
    from simulator.truth_log import truth_figures

    fig = truth_figures(tmp_path / "a", truth, load_rig(fast_rig))
    assert fig["matched"] == 1.0 and len(fig["loops"]) == 2
    for got, want in zip(fig["loops"], _summary(tmp_path / "a")["loops"], strict=True):
        # (the run log keeps 0.1 um: a single point differs by that much, measured 3e-5 mm)
        assert got["mvdpe_mm"] == pytest.approx(want["mvdpe_mm"], abs=1e-3)
        assert got["max_vdpe_mm"] == pytest.approx(want["max_vdpe_mm"], abs=1e-3)
        # the filter's estimate is within a few mm of the truth (tracker noise, marker offset):
        # on the robot's tip, not on the second tool
        assert abs(got["true_mvdpe_mm"] - got["mvdpe_mm"]) < 3.0, fig["loops"]


@pytest.mark.parametrize("command, reason, text", [
    # a drive's EMCY ("fault 2 2310", overcurrent): the end of the tracker-fault run below
    ("mute 3", "HEARTBEAT_LOST", "heartbeat"),
])
def test_drive_faults_stop_with_their_reason(calibration_file, fast_rig, tmp_path, command, reason,
                                            text):
    out = tmp_path / "run"
    with _sim(fast_rig) as sp:
        _schedule(sp, (2.0, command))
        proc = _start_run(sp, calibration_file, out, "--loops", "5", "--no-learning")
        code, _, err = _finish(proc)
    _assert_safety_stop(out, code, err, reason, text)


def _assert_safety_stop(out: Path, code: int, err: str, reason: str, text: str) -> dict:
    """A run that a drive fault stopped: its exit status, reason and text, said on stderr."""
    # a safety stop: not a normal end, not a crash (the unit's restart policy)
    assert code == 3, err[-3000:]
    s = _summary(out)
    assert s["stop"]["reason"] == reason, s["stop"]
    assert f"tdcr run: safety stop: {s['stop']['text']}" in err
    assert text in s["stop"]["text"].lower()
    assert f"stopping: {s['stop']['text']}" in err
    data = _log_intact(out)
    assert data["t_s"][-1] < 5 * LOOP_S  # it did stop early
    return s


def test_hidden_marker_holds_then_resumes_and_corrupt_replies_are_counted_then_an_emcy_stops(
        calibration_file, fast_rig, tmp_path):
    """One learning run, two tracker faults it rides through: the marker hidden for 2 s
    (held, learning paused, resumed), then 30 damaged replies (rejected, counted, said). Then
    a drive's EMCY (overcurrent) ends it: a safety stop with its reason, the run having gone
    on through both tracker faults to it (the EMCY, not a tracker fault, is what stopped it)."""
    out = tmp_path / "run"
    with _sim(fast_rig) as sp:
        _schedule(sp, (2.0, "hide 2"), (7.0, "corrupt 30"), (10.0, "fault 2 2310"))
        proc = _start_run(sp, calibration_file, out, "--loops", "5")
        code, _out, err = _finish(proc)
    s = _assert_safety_stop(out, code, err, "EMCY", "overcurrent")
    assert "tracker lost: holding the pose, learning paused" in err
    assert "tracker back after" in err
    assert s["filter"]["missing"] > 60  # two seconds of 60 Hz frames, at least
    assert s["safety"]["HELD_TRACKER_LOST"] > 100  # held while lost
    data = _log_intact(out)
    assert data["t_s"][-1] > 9.5  # on to the EMCY, past both tracker faults
    # the measured columns say the tool is missing (NaN), not the last frame over again
    hidden = np.isnan(data["measured_x_mm"]) & (data["t_s"] > 1.0) & (data["t_s"] < 9.5)
    assert hidden.sum() > 0.8 * 2.0 * load_rig(fast_rig).loop.rate_hz, hidden.sum()
    # where it was scheduled: the first frame missing at 2.0 s of the run's clock, give or take
    # the lead's ~0.1 s (a tracker frame's latency and period)
    assert 1.8 < data["t_s"][np.flatnonzero(hidden)[0]] < 2.3
    assert np.all(np.isfinite(data["filtered_x_mm"][hidden]))  # the filter predicts on
    # the damaged replies: counted, and a person is told, while it happens and at the end
    assert s["tracker"]["crc_errors"] + s["tracker"]["framing_errors"] >= 20
    assert "damaged or refused repl" in err
    said = [p for p in s["problems"] if "tracker replies" in p]
    assert said and any(p in out_text for p in said for out_text in (err, _out))
    assert s["records"] == {"run_log_dropped": 0, "drives_tx_dropped": 0, "drives_rx_bad": 0}


def test_a_marker_hidden_past_the_hold_limit_stops_the_run(calibration_file, fast_rig,
                                                           tmp_path):
    """``safety.tracker_lost_stop_s``: held that long without a tracker frame, the run ramps to
    straight and stops (TRACKER_GONE, a safety stop): the marker stays hidden here."""
    out = tmp_path / "run"
    with _sim(fast_rig) as sp:
        _schedule(sp, (2.0, "hide 60"))
        proc = _start_run(sp, calibration_file, out, "--loops", "5", "--no-learning",
                          "--set", "safety.tracker_lost_stop_s=1.5")
        code, _out, err = _finish(proc)
    s = _assert_safety_stop(out, code, err, "TRACKER_GONE", "tracker lost too long")
    assert s["stop"]["action"] == "RAMP" and "no tracker frame for 1.5 s" in s["stop"]["text"]
    assert "tracker lost: holding the pose" in err and "tracker back" not in err
    assert s["safety"]["HELD_TRACKER_LOST"] > 1.0 * load_rig(fast_rig).loop.rate_hz
    data = _log_intact(out)
    ramp = np.isnan(data["traj_t_s"])
    rig = load_rig(fast_rig)
    assert ramp.sum() >= rig.safety.stop_ramp_s * rig.loop.rate_hz, ramp.sum()
    # held, not driven, from the hide to the ramp: the commands did not change
    held = ~ramp & (data["t_s"] > data["t_s"][~ramp][-1] - 1.0)
    cmd = np.column_stack([data[f"cmd_p{i}_mm"] for i in range(1, 5)])
    assert np.ptp(cmd[held], axis=0).max() < 1e-3, np.ptp(cmd[held], axis=0)


def test_sigterm_ramps_to_straight_and_disables(calibration_file, fast_rig, tmp_path):
    out = tmp_path / "run"
    with _sim(fast_rig) as sp:
        proc = _start_run(sp, calibration_file, out, "--loops", "5", "--no-learning")
        _wait_run_time(out, proc, 3.0)
        proc.send_signal(signal.SIGTERM)
        code, _, err = _finish(proc)
    assert code == 4, err[-3000:]  # EXIT_OPERATOR_STOP
    s = _summary(out)
    assert s["stop"]["reason"] == "SIGTERM"
    assert s["stop"]["action"] == "RAMP"
    assert "disabled" in err  # the drives were shut down
    data = _log_intact(out)
    assert data["t_s"][-1] < 5 * LOOP_S
    # the ramp is in the run log (its rows have no trajectory time) and it ended with the
    # modules at the straight pose, before the drives were disabled
    ramp = np.isnan(data["traj_t_s"])
    rig = load_rig(fast_rig)
    assert ramp.sum() >= rig.safety.stop_ramp_s * rig.loop.rate_hz, ramp.sum()
    assert ramp[-1] and not ramp[0]
    zero = CalibrationResult.load(calibration_file, load_rig()).zero_mm
    act = np.column_stack([data[f"act_p{i}_mm"] for i in range(1, 5)])
    cmd = np.column_stack([data[f"cmd_p{i}_mm"] for i in range(1, 5)])
    assert np.allclose(cmd[-1], zero, atol=1e-4), (cmd[-1], zero)  # the log keeps 0.1 um
    assert np.allclose(act[-1], zero, atol=0.05), (act[-1], zero)
    assert np.max(np.abs(act[~ramp][-1] - zero)) > 1.0  # it was bent when the ramp began


def test_non_finite_model_output_holds_then_stops(calibration_file, fast_rig, tmp_path):
    """The loop in this process against the simulator; the model turns to NaN after 2 s."""
    import torch

    from controller.loop.control_loop import ControlLoop
    from controller.loop.tip_filter import Registration
    from controller.records.run_log import RunLog
    from controller.trajectories import make_trajectory
    from tdcr.run import prepare_model

    rig = load_rig(fast_rig)
    _, scripted, weights, _ = prepare_model(rig, None)

    class TurnsNaN:
        """NaN from 2 s of trajectory time on (the approach to the first point holds the
        input at that point; the count starts when the input first moves)."""

        def __init__(self) -> None:
            self.first: torch.Tensor | None = None
            self.moving = 0

        def __call__(self, tip: torch.Tensor) -> torch.Tensor:
            if self.first is None:
                self.first = tip.clone()
            if self.moving or not torch.equal(tip, self.first):
                self.moving += 1
            out = scripted(tip)
            return out * float("nan") if self.moving > 2 * rig.loop.rate_hz else out

    calib = CalibrationResult.load(calibration_file, rig)
    with _sim(fast_rig) as sp, rig_on_sim(sp, rig) as (drives, client, _):
        log = RunLog(tmp_path / "run_log.csv")
        loop = ControlLoop(rig, drives, client, TurnsNaN(), weights, calib.zero_mm,
                           Registration.from_calibration(calib.registration),
                           make_trajectory("circle", loop_period_s=LOOP_S), 3,
                           learning=False, lockstep=True, run_log=log)
        result = loop.run()
    assert result.stop.reason.name == "NON_FINITE_OUTPUT"
    assert result.safety_counts["HELD_NON_FINITE"] >= 25
    data = read_run_log(tmp_path / "run_log.csv")
    run = np.isfinite(data["traj_t_s"])  # the trajectory's rows; the stop's ramp follows
    t = data["t_s"][run]
    held = data["cmd_p1_mm"][run][t > 2.01]  # NaN from 2 s on (500 calls at 250 Hz)
    assert held.size >= 20 and np.all(held == held[0])  # the last safe setpoint was held
    assert t[-1] < 2.5  # 25 held ticks (0.1 s), then the stop
    assert not run[-1]  # and the ramp to straight after it is logged
