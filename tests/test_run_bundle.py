"""``tdcr run --rig "$RIG" --bundle calibrations`` as docs/deploy.md runs it (section 7), through
the control loop on ``tdcr sim --lockstep`` with the bundle of ``tdcr calibrate``: the run
folder's layout, its CAN log (read back with python-can), ``tdcr runs`` and ``tdcr report last``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest
from _sim import child_env, start_run

from calibration.bundle import load_bundle
from controller.model_names import DEFAULT_INVERSE_MODEL
from controller.models.weights import model_from_file
from controller.records.run_log import read_run_log
from controller.rig_config import load_rig
from firmware_bridge.can_log import can_log_counts
from simulator.sim_process import SimProcess
from tdcr.runs import RUN_DIR_RE

# one worker runs this module: its module fixture is set up once (pytest-xdist, loadgroup)
pytestmark = pytest.mark.xdist_group("run_bundle")

LOOPS, LOOP_S = 2, 4.0


@pytest.fixture(scope="module")
def bundle_run(sim_bundle) -> dict:
    """One short run from the bundle, into the default run folder under ``cwd/runs``."""
    cwd, rig_path = sim_bundle["cwd"], sim_bundle["rig_path"]
    t0 = time.time()
    with SimProcess("--lockstep", "--rig", str(rig_path)) as sp:
        proc = start_run(sp, None, "--rig", str(rig_path), "--bundle", "calibrations",
                         "--loops", str(LOOPS), "--loop-period-s", str(LOOP_S),
                         "--no-learning", cwd=cwd)  # learning: tests/test_run.py
        out, err = proc.communicate(timeout=240)
    t1 = time.time()
    assert proc.returncode == 0, err[-3000:]
    runs = sorted((cwd / "runs").iterdir())
    assert len(runs) == 1, runs
    return {"run": runs[0], "cwd": cwd, "rig_path": rig_path, "rig": load_rig(rig_path),
            "stdout": out, "stderr": err, "t0": t0, "t1": t1,
            "bundle": load_bundle(sim_bundle["root"], load_rig(rig_path))}


def _tdcr(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tdcr.cli", *args], cwd=cwd,
                          env=child_env(), capture_output=True, text=True, timeout=120)


def test_run_folder_layout(bundle_run):
    run, rig = bundle_run["run"], bundle_run["rig"]
    assert RUN_DIR_RE.match(run.name) and run.name.endswith("-tdcr-default-circle")
    files = {p.name for p in run.iterdir()}
    assert {"run_log.csv", "can.log", "rig.toml", "summary.json",
            "weights_final.safetensors"} <= files
    assert "calibration.json" not in files  # the bundle's calibration was used, none made
    assert (run / "rig.toml").read_bytes() == bundle_run["rig_path"].read_bytes()
    s = json.loads((run / "summary.json").read_text())
    assert s["stop"]["reason"] == "RUN_COMPLETE" and len(s["loops"]) == LOOPS
    # the initial weights are the bundle's, not a de novo start
    assert str(bundle_run["bundle"].weights_path) in s["model"]
    data = read_run_log(run / "run_log.csv")
    assert len(data["t_s"]) > LOOPS * LOOP_S * rig.loop.rate_hz * 0.9
    assert np.all(np.diff(data["t_s"]) > 0)
    model, _ = model_from_file(run / "weights_final.safetensors", rig.robot.length_mm,
                               rig.robot.tendon_radius_mm)
    assert model.model_name == DEFAULT_INVERSE_MODEL  # the de novo network the bundle trained
    assert f"run folder: runs/{run.name}" in bundle_run["stdout"]


def test_can_log_holds_the_drives_traffic(bundle_run):
    run, rig = bundle_run["run"], bundle_run["rig"]
    s = json.loads((run / "summary.json").read_text())
    msgs = list(can.LogReader(run / "can.log"))  # python-can picks its candump reader by .log
    cap = s["can_log"]
    assert cap["dropped"] == 0 and cap["complete"] and cap["file"] == "can.log"
    assert len(msgs) == cap["frames"] == cap["tx"] + cap["rx"] > 0
    # wall-clock times within the run, in time order (but for a frame delayed by a stall)
    ts = np.array([m.timestamp for m in msgs])
    assert bundle_run["t0"] <= ts.min() and ts.max() <= bundle_run["t1"]
    assert np.count_nonzero(np.diff(ts) < 0) <= 1e-3 * len(ts)
    assert {m.channel for m in msgs} == {"remote"}  # the cross-process bus of tdcr sim
    sent = [m for m in msgs if not m.is_rx]
    got = [m for m in msgs if m.is_rx]
    sync = [m for m in sent if m.arbitration_id == 0x080]
    assert len(sync) >= s["ticks"]  # one SYNC per tick (and more for enable / ramp down)
    assert not [m for m in got if m.arbitration_id == 0x080]  # only this master sends SYNC
    for node in rig.drives.node_ids:
        rpdo = [m for m in sent if m.arbitration_id == 0x200 + node]
        tpdo = [m for m in got if m.arbitration_id == 0x180 + node]
        # lockstep: every SYNC is answered by every drive's TPDO1, and every one is in the log
        assert len(rpdo) == len(sync)
        assert len(sync) - 3 <= len(tpdo) <= len(sync)
        # controlword enable operation went out; statusword operation enabled came back
        assert any(int.from_bytes(m.data[:2], "little") == 0x0F for m in rpdo)
        assert any(int.from_bytes(m.data[:2], "little") & 0x6F == 0x27 for m in tpdo)
        # bring-up over SDO (request and reply) and the drive's heartbeat
        assert any(m.arbitration_id == 0x600 + node for m in sent)
        assert any(m.arbitration_id == 0x580 + node for m in got)
        assert any(m.arbitration_id == 0x700 + node for m in got)
    assert any(m.arbitration_id == 0x000 for m in sent)  # NMT
    counts = can_log_counts(run / "can.log")
    assert counts["total"] == len(msgs) and counts["SYNC"] == len(sync)
    assert counts["bad_lines"] == 0


def test_runs_and_report_last_on_the_bundle_run(bundle_run):
    cwd, run = bundle_run["cwd"], bundle_run["run"]
    listed = _tdcr(cwd, "runs")
    assert listed.returncode == 0, listed.stderr
    assert run.name[:15] in listed.stdout and "run_complete" in listed.stdout
    rep = _tdcr(cwd, "report", "last")
    assert rep.returncode == 0, rep.stderr
    md = (run / "report.md").read_text()
    total = can_log_counts(run / "can.log")["total"]
    assert f"can.log: {total} frames" in md and "complete (no frame dropped)" in md
    assert f"can.log: {total} frames" in rep.stdout
    assert (run / "figures" / "tip_path.png").read_bytes()[:4] == b"\x89PNG"
    assert "| 2 |" in md  # the second loop's row


# ------------------------------------------------- docs/deploy.md: reading the CAN log

GUIDE = Path(__file__).resolve().parents[1] / "docs" / "deploy.md"
RUN_LINE = 'RUN="runs/$(ls runs | tail -n 1)"'
GREP_LINE = 'grep -c " 080# T" "$RUN/can.log"'
PLAYER_LINE = 'python -m can.player -i socketcan -c vcan0 "$RUN/can.log"'


def _guide_block(lang: str, containing: str) -> str:
    blocks = GUIDE.read_text().split("```" + lang + "\n")[1:]
    found = [b.split("```", 1)[0] for b in blocks if containing in b]
    assert len(found) == 1, f"docs/deploy.md has no single {lang} block with {containing!r}"
    return found[0]


def test_guide_can_log_commands_run_on_the_run(bundle_run):
    """The guide's shell lines in the lab folder: the newest run, its SYNC count, and the replay
    (here onto a python-can virtual bus, without the log's pauses, printing each frame:
    this machine kind has no vcan0)."""
    cwd, run = bundle_run["cwd"], bundle_run["run"]
    block = _guide_block("sh", "can.player")
    assert block.splitlines() == [RUN_LINE, GREP_LINE, PLAYER_LINE]
    msgs = list(can.LogReader(run / "can.log"))
    syncs = sum(1 for m in msgs if m.arbitration_id == 0x080 and not m.is_rx)
    replay = PLAYER_LINE.replace("-i socketcan -c vcan0",
                                 "-i virtual -c replay --ignore-timestamps -g 0 -v")
    script = f'{RUN_LINE}\necho "RUN=$RUN"\n{GREP_LINE}\n{replay} | grep -c "Timestamp:"\n'
    venv_path = f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"  # activated
    res = subprocess.run(["bash", "-c", script], cwd=cwd, env=child_env(PATH=venv_path),
                         capture_output=True, text=True, timeout=120)
    lines = res.stdout.split()
    assert lines[0] == f"RUN=runs/{run.name}", res.stdout + res.stderr
    assert int(lines[1]) == syncs
    assert int(lines[2]) == len(msgs), res.stderr[-2000:]  # every frame replayed


def test_guide_python_example_reads_the_can_log(bundle_run, tmp_path):
    run, rig = bundle_run["run"], bundle_run["rig"]
    code = _guide_block("python", "can.LogReader")
    example = "runs/20261213-101500-tdcr-default-circle/can.log"
    assert example in code
    script = tmp_path / "example.py"
    script.write_text(code.replace(example, str(run / "can.log")))
    res = subprocess.run([sys.executable, str(script)], env=child_env(), capture_output=True,
                         text=True, timeout=60, check=True)
    got = dict(line.rsplit(" ", 1) for line in res.stdout.splitlines() if line.startswith("0x"))
    msgs = list(can.LogReader(run / "can.log"))
    for node in rig.drives.node_ids:
        want = sum(1 for m in msgs if m.arbitration_id == 0x180 + node and m.is_rx)
        assert int(got[f"0x{0x180 + node:03X} R"]) == want
    assert int(got["0x080 T"]) == sum(1 for m in msgs if m.arbitration_id == 0x080)
    assert "EMCY" not in res.stdout  # a clean run: no drive emergency
