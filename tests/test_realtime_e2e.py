"""End to end in real time: ``tdcr run --calibrate`` (a calibration, then a short learning run)
against a real-time ``tdcr sim`` (no ``--lockstep``: the emulated drives' heartbeat consumer and the
plant run on the wall clock, as on the lab rig).

Every process is started by the test on 127.0.0.1 and stopped at its end. The tests assert
behaviour (it completes, no safety stop, learning happened, the summary is written), never
timing figures: the machine is shared and noisy (``benchmarks.loop`` measures speed).

To keep the wall time small the rig file is the shipped one with quicker calibration moves
(``calibration.move_speed_mm_s`` 10, ``release_mm`` 1, ``registration_directions`` 4) and
4 s trajectory loops; ``drives.tpdo_timeout_cycles`` 15 and ``drives.heartbeat_timeout_cycles``
25, as the README recommends for the emulated rig (its replies come from a process of this
machine's scheduler: TPDOs up to 38 ms late were measured on a loaded 2-vCPU VM, beyond the
hardware defaults of 20 ms and 40 ms past the heartbeat period).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _sim import child_env

from controller.rig_config import default_rig_path, load_rig
from simulator.sim_process import SimProcess

pytestmark = [pytest.mark.realtime, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
QUICK = {"move_speed_mm_s": "10.0", "release_mm": "1.0", "registration_directions": "4",
         "tpdo_timeout_cycles": "15", "heartbeat_timeout_cycles": "25"}
#: above this share of hypervisor steal (the VM's vCPUs not running at all) real time cannot be
#: tested here: the emulated rig's replies then stall for 90-130 ms (measured at 25-36 %)
MAX_STEAL = 0.30


def _steal_fraction(seconds: float = 1.0) -> float:
    """Share of CPU time the hypervisor took from this VM over ``seconds`` (/proc/stat)."""
    def read() -> list[int]:
        with open("/proc/stat") as f:
            return [int(v) for v in f.readline().split()[1:]]

    a = read()
    time.sleep(seconds)
    b = read()
    d = [y - x for x, y in zip(a, b, strict=True)]
    total = sum(d[:8])
    return d[7] / total if total > 0 and len(d) > 7 else 0.0


def _skip_while_stolen() -> None:
    """Skip, visibly, while the hypervisor steals more than MAX_STEAL of the CPU time."""
    if not Path("/proc/stat").exists():
        return
    steal = _steal_fraction()
    if steal > MAX_STEAL:
        pytest.skip(f"hypervisor steal {100 * steal:.0f} % > {100 * MAX_STEAL:.0f} %: this VM's "
                    "vCPUs are not running enough for a real-time test")


def _quick_rig(path: Path) -> Path:
    text = default_rig_path().read_text()
    for key, value in QUICK.items():
        text, n = re.subn(rf"(?m)^{key} = \S+", f"{key} = {value}", text)
        assert n == 1, key
    path.write_text(text)
    return path


def test_run_calibrates_then_learns_in_real_time(tmp_path):
    """``tdcr run --calibrate``: pre-flight, zeroing and registration, then a 2-loop learning
    run, all against one real-time ``tdcr sim`` (the command a lab runs first)."""
    _skip_while_stolen()
    rig_path = _quick_rig(tmp_path / "rig.toml")
    out = tmp_path / "run"
    with SimProcess("--rig", str(rig_path)) as sp:
        proc = subprocess.run(
            [sys.executable, "-m", "tdcr.cli", "run", "--rig", str(rig_path),
             "--calibrate", "--trajectory", "circle", "--loops", "2", "--loop-period-s", "4",
             "--bus", sp.bus, "--tracker-port", sp.pty, "--quiet", "--out", str(out)],
            cwd=tmp_path, env=child_env(), capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "0x8130" not in proc.stderr and "safe state" not in proc.stderr
    # the calibration: saved beside the run, and it registered the tracker
    assert (out / "calibration.json").is_file()
    m = re.search(r"registration residual ([0-9.]+) mm", proc.stderr)
    assert m and float(m.group(1)) < 0.5, proc.stderr[-3000:]
    # the run: complete, in real time, and it learned
    summary = json.loads((out / "summary.json").read_text())
    assert summary["lockstep"] is False
    assert summary["stop"]["reason"] == "RUN_COMPLETE", summary["stop"]
    assert len(summary["loops"]) == 2
    # the learner's update of the first loop's pool was adopted
    assert summary["weights_versions"] and summary["weights_versions"][0]["version"] >= 1
    assert summary["learner_restarts"] == 0
    # the registration sweep measured the tracker's latency and the run's filter used it
    hidden = load_rig(rig_path).plant.tracker
    assert "measured" in summary["tracker_latency"], summary["tracker_latency"]
    assert hidden.latency_s < summary["tracker_latency_s"] \
        < hidden.latency_s + hidden.latency_jitter_s + 0.012, summary["tracker_latency"]


def test_faults_in_real_time_recover_then_stop_safely(sim_bundle, tmp_path):
    """The faults of ``benchmarks.faults`` against a real-time ``tdcr sim``, where nothing
    waits for the controller, in one run: the marker hidden 1 s, 20 damaged tracker replies,
    the tracker's USB cable pulled and put back (held, re-opened off the cycle, tracked on),
    then a drive's EMCY: a safety stop, the drives disabled, the logs and summary complete."""
    from test_run import _log_intact, _wait_run_time

    _skip_while_stolen()
    rig_path = _quick_rig(tmp_path / "rig.toml")
    calibration = sim_bundle["root"] / "current" / "calibration.json"
    out, link = tmp_path / "run", tmp_path / "tracker"
    with SimProcess("--rig", str(rig_path), "--pty-link", str(link)) as sp:
        proc = subprocess.Popen(
            [sys.executable, "-m", "tdcr.cli", "run", "--rig", str(rig_path), "--calibration",
             str(calibration), "--no-learning", "--loops", "3", "--loop-period-s", "4",
             "--bus", sp.bus, "--tracker-port", str(link), "--quiet", "--out", str(out)],
            cwd=tmp_path, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True)
        try:
            for at_s, line in ((1.0, "hide 1"), (3.0, "corrupt 20"), (4.0, "unplug"),
                               (4.5, "replug"), (8.0, "fault 2 2310")):
                _wait_run_time(out, proc, at_s)
                assert sp.command(line).startswith("OK"), line
            _, err = proc.communicate(timeout=120)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        states = sp.command("status")
    assert proc.returncode == 3, err[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["stop"]["reason"] == "EMCY" and summary["lockstep"] is False, summary["stop"]
    assert "tracker back after" in err and "tracker line back" in err, err[-3000:]
    assert summary["tracker"]["line_lost"] == 1 and summary["tracker"]["reopened"] == 1
    assert summary["tracker"]["crc_errors"] + summary["tracker"]["framing_errors"] >= 10
    assert "OPERATION_ENABLED" not in states, states
    assert summary["records"]["run_log_dropped"] == 0 and summary["can_log"]["dropped"] == 0
    data = _log_intact(out)
    assert data["t_s"][-1] > 8.0
