"""``tdcr run --igtl``: targets streamed by an independent pyigtl client into the controller on
``tdcr sim --lockstep``, with online learning on, and the tip streamed back; the watchdog ends
the run when the stream stops. Separate processes over real sockets on 127.0.0.1."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from _sim import child_env, start_run

from calibration.result import CalibrationResult
from controller.rig_config import load_rig
from simulator.sim_process import SimProcess

pyigtl = pytest.importorskip("pyigtl")

#: of the run's (lockstep) clock, whose stamps the tip transforms carry: 60 s of streamed path
#: after the wait for the first target and the approach (~2-4 s), so that three segments of
#: the pool's 100 points (20 s each) are judged: the third on the weights the first two made
STREAM_S = 66.0
RATE_HZ = 50.0  # targets per wall-clock second


def lissajous(t_s: float) -> tuple[float, float]:
    """A 3:2 Lissajous figure, 80 x 60 mm, one period in 40 s (tip speed <= 19 mm/s)."""
    w = 2.0 * math.pi / 40.0
    return 40.0 * math.sin(3.0 * w * t_s), 30.0 * math.sin(2.0 * w * t_s)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def bundle(sim_bundle) -> Path:
    """The suite's calibration bundle: zero, registration and the CC-pretrained weights."""
    path = sim_bundle["root"] / "current"
    CalibrationResult.load(path / "calibration.json", load_rig())
    return path


def test_a_streamed_lissajous_is_tracked_learned_and_the_watchdog_ends_the_run(
        bundle, fast_rig, tmp_path):
    port = free_port()
    out = tmp_path / "run"
    with SimProcess("--lockstep", "--rig", str(fast_rig)) as sp:  # and the run on its rig
        # the last pool is not replayed here (learning.replay_pools 0): that takes a segment
        # more to converge (benchmarks.igtl measures the default); three segments suffice
        proc = start_run(sp, out, "--bundle", str(bundle), "--igtl", str(port),
                         "--set", "igtl.timeout_s=3", "--set", "learning.replay_pools=0")
        client = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)
        tips: list[tuple[float, float, float]] = []  # run time, x, y of TipToBase
        sent, statuses = 0, []
        try:
            deadline = time.monotonic() + 600.0
            run_t = 0.0
            while run_t < STREAM_S:
                assert time.monotonic() < deadline, "the run's clock did not reach 60 s"
                assert proc.poll() is None, proc.communicate()[1][-3000:]
                for msg in client.get_latest_messages():
                    if msg.device_name == "TipToBase":
                        run_t = max(run_t, float(msg.timestamp))
                        tips.append((float(msg.timestamp), float(msg.matrix[0, 3]),
                                     float(msg.matrix[1, 3])))
                    elif msg.device_name in ("Mode", "Status"):
                        statuses.append(msg.string)
                # the target follows the run's clock, as a client synchronised to the robot's
                # tip stamps would: the same path whatever lockstep's pace
                x, y = lissajous(run_t)
                m = np.eye(4)
                m[0, 3], m[1, 3] = x, y
                client.send_message(pyigtl.TransformMessage(m, device_name="Target"),
                                    wait=False)
                sent += 1
                time.sleep(1.0 / RATE_HZ)
            # the stream stops: the watchdog holds, then ramps to straight and stops the run
            stderr = proc.communicate(timeout=240)[1]
            for msg in client.get_latest_messages():
                if msg.device_name in ("Mode", "Status"):
                    statuses.append(msg.string)
        finally:
            client.stop()
            if proc.poll() is None:
                proc.kill()
    assert proc.returncode == 3, stderr[-3000:]  # a safety stop, named
    s = json.loads((out / "summary.json").read_text())
    assert s["stop"]["reason"] == "TARGETS_STOPPED" and "igtl.timeout_s = 3" in s["stop"]["text"]
    assert "no new target for" in stderr
    ig = s["igtl"]
    assert ig["targets_received"] >= 0.8 * sent and ig["targets_taken"] > 300
    assert ig["refused_clients"] == 0 and ig["bad_messages"] == 0
    # the tip stream flowed all along. pyigtl keeps the newest message of each device, so how
    # many arrive depends on the lockstep run's pace against this loop's wall clock (495 on a
    # quiet machine, where 66 s of robot time went by in about 10 s), not on the server; a
    # gap of 3 s of robot time is this loop stalled for ~0.5 s of wall time, a stream that
    # stopped is tens of seconds
    stamps = np.array([row[0] for row in tips])
    assert len(stamps) > 20 and np.max(np.diff(stamps)) < 3.0, (
        stamps[:3], stamps[-3:], np.max(np.diff(stamps)))
    assert ig["transforms_sent"] >= len(tips)
    # online learning on the stream: pools of its points went to the learner and came back
    assert s["trajectory"] == "igtl" and s["trajectory_closed"] is False
    assert len(s["weights_versions"]) >= 2
    assert s["segment_points"] == load_rig().learning.pool_capacity
    # the tip came back on the path: the last 10 s of TipToBase near the target the client
    # sent for that time (it lags by the client's and the robot's latency: a few mm on a path
    # 80 mm wide; a robot that did not follow would be tens of mm off)
    late = np.array([row for row in tips if STREAM_S - 10.0 < row[0] <= STREAM_S])
    want = np.array([lissajous(t) for t in late[:, 0]])
    err = np.hypot(*(late[:, 1:] - want).T)
    assert np.median(err) < 8.0, np.median(err)
    # and where the controller judges it (the target in force against the tip, per point):
    # the CC-pretrained start misses by ~20 mm on this rig; two pools later, ~2 mm
    assert len(s["loops"]) >= 3, s["loops"]
    assert s["loops"][0]["mvdpe_mm"] > 8.0 and s["loops"][2]["mvdpe_mm"] < 4.0, s["loops"]
    assert any("STOPPING" in text or "no new target" in text for text in statuses), statuses


@pytest.mark.realtime
@pytest.mark.slow
def test_in_real_time_a_listener_watches_a_second_commander_is_refused_and_stop_ends_it(
        sim_bundle, tmp_path):
    """Against a real-time ``tdcr sim``: one client streams a circle and ends the run with
    ``Command stop`` (exit 0); a listener receives the tip; a second client that sends a Target
    is refused with a reason and disconnected, the run going on."""
    from test_realtime_e2e import _quick_rig, _skip_while_stolen

    _skip_while_stolen()
    rig_path = _quick_rig(tmp_path / "rig.toml")
    bundle = sim_bundle["root"] / "current"
    port, out = free_port(), tmp_path / "run"
    with SimProcess("--rig", str(rig_path)) as sp:
        proc = subprocess.Popen(
            [sys.executable, "-m", "tdcr.cli", "run", "--rig", str(rig_path), "--bundle",
             str(bundle), "--igtl", f"127.0.0.1:{port}", "--no-learning", "--bus", sp.bus,
             "--tracker-port", sp.pty, "--quiet", "--out", str(out)],
            cwd=tmp_path, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True)
        commander = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)
        listener = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)
        intruder = None
        seen: list[float] = []
        try:
            t0 = time.monotonic()
            while time.monotonic() - t0 < 120.0 and len(seen) < 300:  # ~5 s of tips
                assert proc.poll() is None, proc.communicate()[1][-3000:]
                a = 2.0 * math.pi * (time.monotonic() - t0) / 8.0
                m = np.eye(4)
                m[0, 3], m[1, 3] = 30.0 * math.cos(a), 30.0 * math.sin(a)
                commander.send_message(pyigtl.TransformMessage(m, device_name="Target"),
                                       wait=False)
                tip = listener.wait_for_message("TipToBase", timeout=0)
                if tip is not None and np.all(np.isfinite(tip.matrix)):
                    seen.append(float(tip.matrix[0, 3]))
                if len(seen) == 100 and intruder is None:
                    intruder = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)
                    while not intruder.is_connected():
                        time.sleep(0.01)
                    intruder.send_message(pyigtl.TransformMessage(np.eye(4),
                                                                  device_name="Target"))
                time.sleep(0.02)
            assert len(seen) >= 300, "the listener got no tip transforms"
            refused = intruder.wait_for_message("Refused", timeout=10.0)
            commander.send_message(pyigtl.StringMessage("stop", device_name="Command"),
                                   wait=True)
            _, err = proc.communicate(timeout=60)
        finally:
            for c in (commander, listener, intruder):
                if c is not None:
                    c.stop()
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert refused is not None and "commands the robot" in refused.string, refused
    assert proc.returncode == 0, err[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["stop"]["reason"] == "RUN_COMPLETE" and "sent Command stop" in s["stop"]["text"]
    assert s["lockstep"] is False and s["igtl"]["refused_clients"] == 1
    assert s["igtl"]["clients_total"] == 3 and s["igtl"]["targets_taken"] > 50
    assert max(seen) - min(seen) > 30.0  # the tip went round the circle, not held straight
