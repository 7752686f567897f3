"""The fault matrix (issue 19): every way a lab's run can break, injected end to end, and what
the rig did about it.

``python -m benchmarks.faults [--json PATH] [--cases a,b,...] [--out DIR]`` calibrates once
(``tdcr calibrate`` on a ``tdcr sim --lockstep``), then runs each case in fresh processes:
``tdcr sim --lockstep`` (drives on a served python-can-remote bus on 127.0.0.1, the tracker on a
pty behind a ``--pty-link`` symlink, as udev's ``/dev/serial/by-id`` is), ``tdcr run`` against
it with the learner, and the fault: a command on the simulator's stdin (``FaultInjector``), a
signal to the run or its learner, a bad file, or a bug planted in the controller
(``benchmarks.fault_hooks``: an exception in the cycle, a model turning NaN).

Each case's row: when it was injected (trajectory time from the run log, wall clock), when and
how it was detected (the run's first log line naming it, ``detected_ms`` after the injection),
the stop reason or the recovery, whether the drives ended disabled (the drives' states as the
emulated drives report them, ``status``, and their last statuswords in the CAN log), the tip's
distance from the straight pose when they were disabled (constant-curvature tip of the
drives' reported positions in the CAN log), whether the run log and the CAN log are complete
to the stop (rows continuous at the cycle, nothing dropped, the files closed on a whole line),
whether ``summary.json`` was written, and the exit code against the expected one. A case is
``ok`` when it ``ended_safe``, its logs are complete, its summary written, and either it stopped
with the expected exit code or (a recoverable fault) it recovered and the run completed.

Lockstep makes the cases repeatable; ``--realtime`` runs every case against a real-time
``tdcr sim`` instead (the relaxed TPDO and heartbeat timeouts the README gives for the emulated
rig on a shared VM; a 300 ms freeze of the whole rig is then a lost TPDO, a safety stop), and
``tests/test_realtime_e2e.py`` runs a sequence of them in the suite. The truth (the real tip)
is read in the outlier case, to show that the filter took no outlier for the tip, and in the
camera cases (issue 20: the camera moved by 50 mm and 5 deg mid-run, with and without a
reference tool on the robot's base, and without the stop rule), for the tip error before and
after the move; every other figure is what the controller's own records and the drives say.
The camera cases run 8 loops, learning from the de novo model as the other cases do, and move
the camera in loop 6, once the loop is in application mode (the model frozen): loop 5 is the
tip error before, loop 7 after; the case with the reference calibrates once more, with
``[tracker] reference_rom = "placeholder"`` (zeroing and registration only).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.report import machine_info, parser, print_rows, write_json
from controller.kinematics import tip_from_cable_lengths
from controller.learning.learner import PROCESS_NAME
from controller.records.run_log import read_run_log
from controller.rig_config import RigConfig, default_rig_path, load_rig
from firmware_bridge import cia402
from firmware_bridge.can_log import read_can_log
from firmware_bridge.pdo_frames import parse_tpdo1
from simulator.sim_process import SimProcess
from simulator.truth_log import read_truth_log, true_tips_for_run_log, truth_figures

ROOT = Path(__file__).resolve().parents[1]
LOOP_S = 4.0  # short loops: the matrix is about stopping, not accuracy
LOOPS = 4
INJECT_S = 2.0  # trajectory time of most injections
#: the learner's watchdog for the hung case (wall seconds; the shipped 10 s outlasts a run)
HUNG_S = 2.0
_STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) ")


@dataclasses.dataclass(frozen=True)
class Case:
    """One fault: how it is injected, what exit code it must give, what names its detection."""

    name: str
    fault: str  # in words
    expected_exit: int
    recoverable: bool  # the run should recover and complete (else: stop safely)
    detect: str  # regex of the run's log line that shows the fault was noticed ("": none)
    run: Callable[[Ctx, Case, Path], dict[str, Any]]
    #: against a real-time simulator, where it differs: (exit, recoverable)
    realtime: tuple[int, bool] | None = None

    def in_mode(self, lockstep: bool) -> Case:
        """The case as a lockstep or a real-time run expects it."""
        if lockstep or self.realtime is None:
            return self
        code, recoverable = self.realtime
        return dataclasses.replace(self, expected_exit=code, recoverable=recoverable)


@dataclasses.dataclass
class Ctx:
    """What every case shares: the rig, the calibration, the folder."""

    rig: RigConfig
    rig_path: Path
    calibration: Path
    bundle: Path
    work: Path
    lockstep: bool = True
    #: the rig with a reference tool and its calibration (made when a case first needs it)
    reference: Ctx | None = None


# ---------------------------------------------------------------------------------------------
# running a case


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(ROOT))


class _Lines:
    """A child's stderr, read in a thread: each line with the wall time it came."""

    def __init__(self, stream) -> None:
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            self.lines.append(line)

    def join(self) -> str:
        self._thread.join(timeout=10.0)
        return "".join(self.lines)


def _run_cmd(ctx: Ctx, sp: SimProcess | None, out: Path, *extra: str,
             calibration: bool = True, loops: int = LOOPS) -> list[str]:
    cmd = ["--trajectory", "circle", "--loops", str(loops), "--loop-period-s", str(LOOP_S),
           "--quiet", "--out", str(out), "--rig", str(ctx.rig_path)]
    if calibration:
        cmd += ["--calibration", str(ctx.calibration)]
    if sp is not None:
        cmd += ["--bus", sp.bus, "--tracker-port", str(ctx.work / "tracker")]
        cmd += ["--lockstep"] if ctx.lockstep else []
    return cmd + list(extra)


def _start(args: list[str], hook: tuple[str, float] | None = None) -> subprocess.Popen:
    if hook is None:
        cmd = [sys.executable, "-m", "tdcr.cli", "run", *args]
    else:
        cmd = [sys.executable, "-m", "benchmarks.fault_hooks", hook[0], str(hook[1]), "--",
               *args]
    return subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _traj_time(out: Path) -> float:
    """The newest trajectory time (s) in the run log (flushed every 0.5 s), NaN before."""
    path = out / "run_log.csv"
    if not path.exists() or b"\n" not in path.read_bytes()[:4096]:
        return math.nan
    t = read_run_log(path)["traj_t_s"]
    t = t[np.isfinite(t)]
    return float(t[-1]) if len(t) else math.nan


def _wait_traj(out: Path, proc: subprocess.Popen, t_s: float, timeout_s: float = 180.0) -> float:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        t = _traj_time(out)
        if t >= t_s:
            return t
        time.sleep(0.05)
    return math.nan


def _learner_pids(proc: subprocess.Popen) -> list[int]:
    found = subprocess.run(["pgrep", "-x", "-P", str(proc.pid), PROCESS_NAME],
                           capture_output=True, text=True).stdout.split()
    return [int(p) for p in found]


def _sim(ctx: Ctx, *extra: str) -> SimProcess:
    return SimProcess(*(["--lockstep"] if ctx.lockstep else []), "--rig", str(ctx.rig_path),
                      "--pty-link",
                      str(ctx.work / "tracker"), *extra)


def _finish(proc: subprocess.Popen, timeout_s: float = 240.0) -> tuple[int, str]:
    try:
        _, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        err += "\nbenchmarks.faults: killed after the time limit"
    return proc.returncode, err


def _sim_run(ctx: Ctx, case: Case, out: Path, actions: list[tuple[float, Callable]], *,
             sim_args: tuple[str, ...] = (), run_args: tuple[str, ...] = (),
             hook: tuple[str, float] | None = None, loops: int = LOOPS) -> dict[str, Any]:
    """A run on a lockstep simulator; each action (trajectory time, fn(sp, proc) -> words)
    is done once the run log reaches its time."""
    with _sim(ctx, *sim_args) as sp:
        t0 = time.monotonic()
        proc = _start(_run_cmd(ctx, sp, out, *run_args, loops=loops), hook)
        injected_at, injected_wall, said = math.nan, None, []
        for at_s, act in actions:
            t = _wait_traj(out, proc, at_s)
            if math.isnan(t):
                said.append(f"the run ended before t = {at_s} s")
                break
            wall = datetime.now()
            said.append(f"{act(sp, proc)} at t = {t:.2f} s")
            if injected_wall is None:
                injected_at, injected_wall = t, wall
        code, err = _finish(proc)
        wall_s = time.monotonic() - t0
        drives = _drive_states(sp)
    row = {"injected_at_s": injected_at, "injection": "; ".join(said), "wall_s": wall_s}
    return {**row, **_outcome(ctx, case, out, code, err, injected_wall, drives)}


def _sim_command(line: str) -> Callable:
    def act(sp: SimProcess, proc: subprocess.Popen) -> str:
        answer = sp.command(line)
        if not answer.startswith("OK"):
            raise RuntimeError(f"the simulator refused {line!r}: {answer}")
        return line

    return act


def _signal(sig: int) -> Callable:
    def act(sp: SimProcess, proc: subprocess.Popen) -> str:
        proc.send_signal(sig)
        return signal.Signals(sig).name

    return act


def _signal_learner(sig: int, times: int = 1, every_s: float = 0.0) -> Callable:
    """``sig`` to the run's learner; ``times`` > 1: to each new learner as it appears."""
    def act(sp: SimProcess, proc: subprocess.Popen) -> str:
        seen: set[int] = set()
        deadline = time.monotonic() + 120.0
        while len(seen) < times and time.monotonic() < deadline and proc.poll() is None:
            for pid in _learner_pids(proc):
                if pid not in seen:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, sig)
                    seen.add(pid)
            time.sleep(every_s or 0.05)
        return f"{signal.Signals(sig).name} to {len(seen)} learner(s)"

    return act


def _drive_states(sp: SimProcess) -> dict[int, str]:
    """The emulated drives' own CiA 402 states (``status`` on the simulator's stdin)."""
    try:
        answer = sp.command("status")
    except Exception as exc:  # the simulator is gone: nothing known
        return {0: f"unknown ({exc})"}
    out = {}
    for item in answer.split()[2:]:
        node, state = item.split(":", 1)
        out[int(node)] = state.split("/")[0]
    return out


# ---------------------------------------------------------------------------------------------
# what a case left behind


def _outcome(ctx: Ctx, case: Case, out: Path, code: int, err: str,
             injected_wall: datetime | None, drives: dict[int, str]) -> dict[str, Any]:
    summary = _summary(out)
    stop = (summary or {}).get("stop") or {}
    detected_ms, detection = _detection(err, case.detect, injected_wall)
    logs = _logs_complete(ctx, out, summary)
    can = _can_end(ctx, out, summary)
    enabled = [n for n, s in drives.items() if s == "OPERATION_ENABLED" or s.startswith("unkn")]
    # the CAN log confirms it, unless the bus itself went away (then nothing more is logged
    # and the drives' heartbeat consumers stopped them: their own states say so)
    ended_safe = not enabled and (not can["enabled_at_end"] or stop.get("reason") == "BUS_ERROR")
    completed = stop.get("reason") == "RUN_COMPLETE"
    recovered = (completed and code == 0) if case.recoverable else None
    ok = (ended_safe and logs["complete"] and summary is not None and code == case.expected_exit
          and (recovered is not False))
    return {"fault": case.fault, "detected_ms": detected_ms, "detection": detection,
            "stop_reason": stop.get("reason"), "stop_text": stop.get("text", ""),
            "phase": (summary or {}).get("phase"), "recovered": recovered,
            "drives_disabled": not enabled, "drive_states": drives,
            "tip_from_straight_mm": can["tip_from_straight_mm"],
            "ended_safe": ended_safe, "logs_complete": logs["complete"], "logs": logs,
            "summary_written": summary is not None, "exit_code": code,
            "expected_exit_code": case.expected_exit, "ok": ok,
            "learner": _learner_figures(summary), "tracker": _tracker_figures(summary),
            "stderr_tail": err[-1500:] if not ok else ""}


def _summary(out: Path) -> dict[str, Any] | None:
    try:
        data = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and "stop" in data else None


def _detection(err: str, pattern: str, injected: datetime | None) -> tuple[float | None, str]:
    """(ms from the injection to the first matching log line after it, that line)."""
    if not pattern:
        return None, ""
    rx = re.compile(pattern)
    for line in err.splitlines():
        m = _STAMP.match(line)
        if not m or not rx.search(line):
            continue
        at = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f")
        if injected is not None and at < injected.replace(microsecond=injected.microsecond
                                                          // 1000 * 1000):
            continue
        ms = (at - injected).total_seconds() * 1e3 if injected is not None else None
        return (round(max(ms, 0.0), 1) if ms is not None else None), line[24:].strip()[:160]
    return None, ""


def _logs_complete(ctx: Ctx, out: Path, summary: dict[str, Any] | None) -> dict[str, Any]:
    """The run log and the CAN log, where the run opened them: whole lines, the rows one
    cycle apart, nothing dropped (the summary's counters)."""
    res: dict[str, Any] = {}
    cycle = 1.0 / ctx.rig.loop.rate_hz
    ok = True
    path = out / "run_log.csv"
    if path.exists():
        raw = path.read_bytes()
        data = read_run_log(path)
        t = data["t_s"]
        gaps = np.diff(t) if len(t) > 1 else np.zeros(0)
        res["run_log_rows"] = len(t)
        res["run_log_max_gap_s"] = float(gaps.max()) if len(gaps) else 0.0
        dropped = ((summary or {}).get("records") or {}).get("run_log_dropped", -1)
        res["run_log_dropped"] = dropped
        # lockstep: a row every cycle; real time: a tick the machine late by more than the
        # drives' TPDO timeout would have stopped the run, so no longer gap may be left
        max_gap = 1.5 * cycle if ctx.lockstep else \
            (ctx.rig.drives.tpdo_timeout_cycles + 1) * cycle
        ok &= raw.endswith(b"\n") and len(t) > 0 and bool(np.all(gaps > 0)) \
            and res["run_log_max_gap_s"] < max_gap and dropped == 0
    else:
        res["run_log_rows"] = None  # the run stopped before its loop: nothing to record
    can_path = out / "can.log"
    if can_path.exists():
        cl = (summary or {}).get("can_log") or {}
        res["can_log_dropped"] = cl.get("dropped", -1)
        ok &= can_path.read_bytes().endswith(b"\n") and res["can_log_dropped"] == 0
    res["complete"] = bool(ok)
    return res


def _can_end(ctx: Ctx, out: Path, summary: dict[str, Any] | None) -> dict[str, Any]:
    """From the drives' TPDO1s in the CAN log: were they all disabled by the end, and where
    was the tip (constant curvature of their positions) when the last one was."""
    res = {"enabled_at_end": False, "tip_from_straight_mm": None}
    path = out / "can.log"
    if not path.exists():
        return res
    ids = ctx.rig.drives.node_ids
    idx = {0x180 + n: i for i, n in enumerate(ids)}
    state: list[cia402.State | None] = [None] * len(ids)
    pos = [0] * len(ids)
    disabled_at: list[int] | None = None
    boot = {0x700 + n: i for i, n in enumerate(ids)}
    for msg in read_can_log(path):
        i = idx.get(msg.arbitration_id)
        if i is None:
            j = boot.get(msg.arbitration_id)
            if j is not None and bytes(msg.data) == b"\x00":  # boot-up: a drive that boots
                state[j] = cia402.State.SWITCH_ON_DISABLED  # has its power stage off
            continue
        if len(msg.data) != 6:
            continue
        sw, counts = parse_tpdo1(bytes(msg.data))
        state[i] = cia402.decode_state(sw)
        pos[i] = counts
        off = all(s is not None and s != cia402.State.OPERATION_ENABLED for s in state)
        if off and disabled_at is None:
            disabled_at = list(pos)
        elif not off:
            disabled_at = None
    res["enabled_at_end"] = any(s == cia402.State.OPERATION_ENABLED for s in state)
    final = disabled_at if disabled_at is not None else pos
    zero = np.asarray(_zero(ctx), dtype=float)
    p_mm = np.asarray(final, dtype=float) / ctx.rig.drives.counts_per_mm
    s, d = ctx.rig.robot.length_mm, ctx.rig.robot.tendon_radius_mm
    tip = tip_from_cable_lengths(zero + s - p_mm, s, d)
    res["tip_from_straight_mm"] = round(float(np.linalg.norm(tip - np.array([0.0, 0.0, s]))), 3)
    return res


def _zero(ctx: Ctx) -> list[float]:
    return json.loads(ctx.calibration.read_text())["zeroing"]["zero_mm"]


def _learner_figures(summary: dict[str, Any] | None) -> dict[str, Any]:
    ln = (summary or {}).get("learner") or {}
    return {k: ln.get(k) for k in ("restarts", "learning_off") if k in ln}


def _tracker_figures(summary: dict[str, Any] | None) -> dict[str, Any]:
    tr = (summary or {}).get("tracker") or {}
    keys = ("crc_errors", "framing_errors", "line_lost", "reopened")
    return {k: tr.get(k) for k in keys if k in tr}


# ---------------------------------------------------------------------------------------------
# the cases


def _on_sim(*commands: tuple[float, str], **kw: Any) -> Callable:
    def run(ctx: Ctx, case: Case, out: Path) -> dict[str, Any]:
        return _sim_run(ctx, case, out, [(t, _sim_command(c)) for t, c in commands], **kw)

    return run


def _with(action: Callable, at_s: float = INJECT_S, **kw: Any) -> Callable:
    def run(ctx: Ctx, case: Case, out: Path) -> dict[str, Any]:
        return _sim_run(ctx, case, out, [(at_s, action)], **kw)

    return run


def _hooked(fault: str) -> Callable:
    def run(ctx: Ctx, case: Case, out: Path) -> dict[str, Any]:
        row = _sim_run(ctx, case, out, [], hook=(fault, INJECT_S))
        # planted at trajectory time INJECT_S: detected when the trajectory stopped (run log)
        row["injected_at_s"] = INJECT_S
        row["injection"] = f"planted at t = {INJECT_S} s (benchmarks.fault_hooks {fault})"
        t = read_run_log(out / "run_log.csv")["traj_t_s"] if (out / "run_log.csv").exists() \
            else np.zeros(0)
        t = t[np.isfinite(t)]
        if len(t):
            # the fault's tick is the one after the last logged (its row is never written)
            stop_t = float(t[-1]) + 1.0 / ctx.rig.loop.rate_hz
            row["detected_ms"] = round(max(0.0, stop_t - INJECT_S) * 1e3, 1)
            row["detection"] = f"the trajectory stopped at t = {stop_t:.3f} s"
        return row

    return run


def _second_tool(ctx: Ctx, case: Case, out: Path) -> dict[str, Any]:
    row = _sim_run(ctx, case, out, [], sim_args=("--second-tool",))
    # it followed the robot's tool, not the pointer on the bench at the base's height: the
    # estimate's z stays near the tip's (the robot's length), never near the base's
    data = read_run_log(out / "run_log.csv")
    z = data["filtered_z_mm"][np.isfinite(data["traj_t_s"])]
    row["estimate_z_min_mm"] = round(float(np.min(z)), 2)
    row["recovered"] = bool(row["recovered"]
                            and row["estimate_z_min_mm"] > 0.5 * ctx.rig.robot.length_mm)
    row["ok"] = bool(row["ok"] and row["recovered"])
    return row


def _outliers(ctx: Ctx, case: Case, out: Path) -> dict[str, Any]:
    truth = out.with_name(f"{out.name}.truth.csv")
    truth.parent.mkdir(parents=True, exist_ok=True)
    truth.unlink(missing_ok=True)
    row = _sim_run(ctx, case, out, [(INJECT_S, _sim_command("outliers 2 40"))],
                   sim_args=("--truth-log", str(truth)))
    # no outlier was taken for the tip: no row whose estimate sits (within 5 mm) on the frame
    # just measured while that frame is an outlier, more than 20 mm from the true tip (the
    # simulator's truth log, read here only, never by the run; a good frame lags a fast tip
    # by the tracker's latency, a few mm, which is no outlier)
    data = read_run_log(out / "run_log.csv")
    tips = true_tips_for_run_log(data, read_truth_log(truth), ctx.rig.drives.counts_per_mm)
    est = np.column_stack([data[f"filtered_{a}_mm"] for a in "xyz"])
    meas = np.column_stack([data[f"measured_{a}_mm"] for a in "xyz"])
    with np.errstate(invalid="ignore"):
        on_outlier = (np.linalg.norm(est - meas, axis=1) < 5.0) & \
            (np.linalg.norm(meas - tips, axis=1) > 20.0) & np.isfinite(data["traj_t_s"])
    row["rows_on_an_outlier"] = int(on_outlier.sum())
    on_path = np.isfinite(data["traj_t_s"]) & np.isfinite(tips[:, 0])
    row["estimate_true_error_max_mm"] = round(float(np.max(
        np.linalg.norm(est - tips, axis=1)[on_path])), 2)
    row["truth_rows_matched"] = round(float(np.isfinite(tips[:, 0]).mean()), 3)
    row["recovered"] = bool(row["recovered"] and row["rows_on_an_outlier"] == 0
                            and row["truth_rows_matched"] > 0.9)
    row["ok"] = bool(row["ok"] and row["recovered"])
    return row


def _file_case(make: Callable[[Ctx, Path], list[str]]) -> Callable:
    """A run refused before anything moves (bad input): no simulator needed."""
    def run(ctx: Ctx, case: Case, out: Path) -> dict[str, Any]:
        t0 = time.monotonic()
        proc = _start(make(ctx, out))
        code, err = _finish(proc, 120.0)
        row = {"injected_at_s": 0.0, "injection": "at start", "wall_s": time.monotonic() - t0}
        res = _outcome(ctx, case, out, code, err, None, {})
        res["detected_ms"] = round((time.monotonic() - t0) * 1e3, 1)  # the refusal is the exit
        res["detection"] = next((ln.strip() for ln in err.splitlines() if "tdcr run:" in ln),
                                "")[:160]
        return {**row, **res}

    return run


def _bad_rig(ctx: Ctx, out: Path) -> list[str]:
    bad = ctx.work / "bad_rig.toml"
    bad.write_text(ctx.rig_path.read_text().replace("rate_hz = 250.0", "rate_hz = -1.0"))
    args = _run_cmd(ctx, None, out)
    return [*args[:args.index("--rig")], "--rig", str(bad), "--calibration",
            str(ctx.calibration)]


def _tampered(ctx: Ctx, out: Path) -> list[str]:
    copy = ctx.work / "tampered_bundle"
    shutil.rmtree(copy, ignore_errors=True)
    shutil.copytree(ctx.bundle, copy)
    path = copy / "calibration.json"
    data = bytearray(path.read_bytes())
    data[30] ^= 0x01
    path.write_bytes(bytes(data))
    return [*_run_cmd(ctx, None, out, calibration=False), "--bundle", str(copy)]


def _sigterm_in(phase: str) -> Callable:
    """SIGTERM while ``tdcr run --calibrate`` is in bring-up or calibration (by the CAN log:
    bring-up is its first frames, zeroing streams a SYNC and four RPDOs every tick)."""
    # can.log is created as bring-up begins; zeroing is well under way at 400 kB
    threshold = {"bring-up": 0, "calibration": 400_000}[phase]

    def run(ctx: Ctx, case: Case, out: Path) -> dict[str, Any]:
        with _sim(ctx) as sp:
            t0 = time.monotonic()
            args = _run_cmd(ctx, sp, out, "--calibrate", calibration=False)
            proc = _start(args)
            can_log = out / "can.log"
            deadline = time.monotonic() + 120.0
            while not (can_log.exists() and can_log.stat().st_size >= threshold):
                if proc.poll() is not None or time.monotonic() > deadline:
                    break
                time.sleep(0.005)
            injected = datetime.now()
            proc.send_signal(signal.SIGTERM)
            code, err = _finish(proc)
            drives = _drive_states(sp)
        row = {"injected_at_s": None, "injection": f"SIGTERM once can.log had {threshold} B",
               "wall_s": time.monotonic() - t0}
        res = _outcome(ctx, case, out, code, err, injected, drives)
        if res["phase"] != phase:  # it must have hit the phase it is about
            res["ok"] = False
        return {**row, **res}

    return run


CAMERA_MOVE = "camera 50 0 0 5"  # 50 mm along the camera's x, 5 deg about its viewing axis
CAMERA_LOOPS = 8
CAMERA_AT_S = 5.5 * LOOP_S  # mid loop 6: loop 5 is before the move, loop 7 after it


def _reference_ctx(ctx: Ctx) -> Ctx:
    """The shared rig with ``reference_rom = "placeholder"`` and a calibration made with it
    (zeroing and registration of the reference tool's frame; once per benchmark run). The
    filter is told the relative pose's noise, ``loop.measurement_noise_mm = 0.4`` (~0.37 mm
    per axis measured on the simulated tracker, docs/controller.md)."""
    if ctx.reference is None:
        rig_path = ctx.work / "reference_rig.toml"
        text = ctx.rig_path.read_text()
        text, n_ref = re.subn(r'(?m)^reference_rom = ""', 'reference_rom = "placeholder"', text)
        text, n_noise = re.subn(r"(?m)^measurement_noise_mm = \S+", "measurement_noise_mm = 0.4",
                                text)
        assert n_ref == n_noise == 1
        rig_path.write_text(text)
        print("    calibrating with the reference tool ...", file=sys.stderr, flush=True)
        bundle = calibrate(ctx.work, rig_path, "--skip-collection", "--train", "none",
                           root=ctx.work / "reference-calibrations").resolve()
        ctx.reference = dataclasses.replace(ctx, rig=load_rig(rig_path), rig_path=rig_path,
                                            calibration=bundle / "calibration.json",
                                            bundle=bundle)
    return ctx.reference


def _camera(reference: bool, *run_args: str, loops: int = CAMERA_LOOPS) -> Callable:
    """The camera moved mid-run; the row adds the tip error per loop (MVDPE of the filtered
    tip, as the run measured it, and of the true tip from the simulator's truth log, mm) and
    the loops before and after the move (5 and 7)."""
    def run(ctx: Ctx, case: Case, out: Path) -> dict[str, Any]:
        on = _reference_ctx(ctx) if reference else ctx
        truth = out.with_name(f"{out.name}.truth.csv")
        truth.parent.mkdir(parents=True, exist_ok=True)
        truth.unlink(missing_ok=True)
        row = _sim_run(on, case, out, [(CAMERA_AT_S, _sim_command(CAMERA_MOVE))],
                       sim_args=("--truth-log", str(truth)), run_args=run_args, loops=loops)
        summary = _summary(out) or {}
        row["max_jump_mm"] = (summary.get("filter") or {}).get("max_jump_mm")
        row["tracker_frame"] = summary.get("tracker_frame")
        if (out / "run_log.csv").exists() and summary.get("loops"):
            loops_fig = truth_figures(out, truth, on.rig)["loops"]
            row["tip_error_loops"] = [
                {"loop": lp["loop"], "measured_mvdpe_mm": round(lp["mvdpe_mm"], 3),
                 "true_mvdpe_mm": round(lp["true_mvdpe_mm"], 3)} for lp in loops_fig]
            before, after = int(CAMERA_AT_S // LOOP_S) - 1, int(CAMERA_AT_S // LOOP_S) + 1
            if len(loops_fig) > before:
                b = loops_fig[before]
                row["tip_error_before_mm"] = {"measured": round(b["mvdpe_mm"], 3),
                                              "true": round(b["true_mvdpe_mm"], 3)}
            if len(loops_fig) > after:
                a = loops_fig[after]
                row["tip_error_after_mm"] = {"measured": round(a["mvdpe_mm"], 3),
                                             "true": round(a["true_mvdpe_mm"], 3)}
                row["tip_error_change_mm"] = {
                    k: round(abs(row["tip_error_after_mm"][k] - row["tip_error_before_mm"][k]),
                             3) for k in ("measured", "true")}
        if reference and row["ok"]:  # the robot's frame held: the error did not change
            change = row.get("tip_error_change_mm") or {}
            row["ok"] = bool(change) and max(change.values()) < 0.5
        return row

    return run


def _interrupted_calibration(ctx: Ctx, case: Case, out: Path) -> dict[str, Any]:
    """``tdcr calibrate`` interrupted (SIGINT) while it collects: the bundle root keeps its
    current bundle, no new or half-written one (its summary is its refusal and exit 130)."""
    root = ctx.bundle.parent.parent
    before = sorted(p.name for p in (root / "bundles").iterdir())
    with _sim(ctx) as sp:
        t0 = time.monotonic()
        cmd = [sys.executable, "-m", "tdcr.cli", "calibrate", "--rig", str(ctx.rig_path),
               "--bus", sp.bus, "--tracker-port", str(ctx.work / "tracker"),
               *(["--lockstep"] if ctx.lockstep else []), "--no-progress", "--out", str(root)]
        proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        lines = _Lines(proc.stderr)
        deadline = time.monotonic() + 180.0
        while time.monotonic() < deadline and proc.poll() is None:
            if any("collecting" in ln for ln in lines.lines):
                break
            time.sleep(0.05)
        time.sleep(1.0)
        injected = datetime.now()
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=120)
        err = lines.join()
        drives = _drive_states(sp)
    after = sorted(p.name for p in (root / "bundles").iterdir())
    leftovers = [p.name for p in root.iterdir() if p.name.startswith(".tmp-")]
    detected_ms, detection = _detection(err, case.detect, injected)
    kept = after == before and not leftovers
    enabled = [n for n, s in drives.items() if s == "OPERATION_ENABLED"]
    ended_safe = not enabled and "ramped to the zero" in err
    return {"injected_at_s": None, "injection": "SIGINT 1 s into the collection",
            "wall_s": time.monotonic() - t0, "fault": case.fault, "detected_ms": detected_ms,
            "detection": detection, "stop_reason": "SIGINT", "stop_text": "no bundle written"
            if "no bundle written" in err else "", "phase": "calibration", "recovered": None,
            "drives_disabled": not enabled, "drive_states": drives,
            "tip_from_straight_mm": None, "ended_safe": ended_safe, "logs_complete": kept,
            "logs": {"bundles_before": len(before), "bundles_after": len(after),
                     "tmp_leftovers": leftovers, "complete": kept},
            "summary_written": kept and "no bundle written" in err, "exit_code": code,
            "expected_exit_code": case.expected_exit,
            "ok": ended_safe and kept and code == case.expected_exit,
            "stderr_tail": err[-1500:]}


HUNG = ("--set", f"learning.learner_hung_s={HUNG_S}")
CASES: list[Case] = [
    Case("emcy", "drive 2 EMCY 0x2310 (overcurrent)", 3, False, r"safe state",
         _on_sim((INJECT_S, "fault 2 2310"))),
    Case("heartbeat_lost", "drive 3 stops its heartbeat", 3, False, r"safe state|heartbeat",
         _on_sim((INJECT_S, "mute 3"))),
    Case("learner_killed", "the learner process SIGKILLed", 0, True, r"learner",
         _with(_signal_learner(signal.SIGKILL))),
    Case("marker_hidden_2s", "the marker hidden for 2 s", 0, True, r"tracker lost",
         _on_sim((INJECT_S, "hide 2"))),
    Case("corrupt_tracker_burst", "30 tracker replies with a flipped bit", 0, True,
         r"damaged", _on_sim((INJECT_S, "corrupt 30"))),
    Case("non_finite_model_output", "the model's output NaN from t = 2 s", 3, False,
         r"stopping: non-finite", _hooked("nan-output")),
    Case("sigterm", "SIGTERM to tdcr run in the loop", 4, False, r"stopping: SIGTERM",
         _with(_signal(signal.SIGTERM))),
    Case("interrupted_calibration", "SIGINT to tdcr calibrate while it collects", 130, False,
         r"interrupt|SIGINT|ramp", _interrupted_calibration),
    Case("tampered_bundle", "a bundle's calibration.json changed by one bit", 2, False, "",
         _file_case(_tampered)),
    Case("bad_rig_file", "loop.rate_hz = -1 in the rig file", 2, False, "",
         _file_case(_bad_rig)),
    Case("exception_in_cycle", "RuntimeError raised in the cycle (a planted bug)", 1, False,
         r"exception in the cycle", _hooked("raise-in-cycle")),
    Case("sigterm_bring_up", "SIGTERM during the drives' bring-up", 4, False,
         r"stopped during|SIGTERM", _sigterm_in("bring-up")),
    Case("sigterm_calibration", "SIGTERM during tdcr run --calibrate's zeroing", 4, False,
         r"stopped during|SIGTERM", _sigterm_in("calibration")),
    Case("tracker_unplugged", "the tracker's serial line gone 1 s (pty closed), then back",
         0, True, r"tracker line lost",
         _on_sim((INJECT_S, "unplug"), (INJECT_S + 0.5, "replug"))),
    Case("can_transport_lost", "the CAN bus server's clients disconnected, server closed", 3,
         False, r"safe state|bus receive failed", _on_sim((INJECT_S, "kill-bus"))),
    Case("drive_reboot", "drive 2 resets (boot-up, pre-operational, PDO mapping lost)", 3,
         False, r"safe state", _on_sim((INJECT_S, "reboot 2"))),
    Case("following_error", "module 3's spindle blocked", 3, False, r"safe state",
         _on_sim((INJECT_S, "jam 3"))),
    Case("learner_hung", "the learner SIGSTOPped", 0, True, r"heartbeat is",
         _with(_signal_learner(signal.SIGSTOP), run_args=HUNG, loops=6)),
    Case("learner_crash_loop", "every learner SIGKILLed as it starts (budget + 1)", 0, True,
         r"learning off", _with(_signal_learner(signal.SIGKILL, times=4), loops=6)),
    # lockstep: simulated time stands still with the rig, nothing to notice; real time: 300 ms
    # of silence from every drive is a lost TPDO (drives.tpdo_timeout_cycles), a safety stop
    Case("stall_300ms", "the whole simulator frozen 300 ms", 0, True, r"safe state|TPDO",
         _on_sim((INJECT_S, "stall 300")), realtime=(3, False)),
    Case("outlier_burst", "2 s of tracker frames 40 mm off in random directions", 0, True,
         r"tracker lost", _outliers),
    Case("second_tool", "a tracked pointer in view on the first port handle", 0, True, "",
         _second_tool),
    Case("camera_moved", "the camera moved 50 mm and 5 deg, no reference tool", 3, False,
         r"the measured tip jumped", _camera(False)),
    Case("camera_moved_with_reference", "the camera moved 50 mm and 5 deg, the tip measured "
         "relative to a reference tool on the base", 0, True, "", _camera(True)),
    # what the stop rule prevents: the run goes on, learning, on the stale registration
    Case("camera_moved_rule_off", "the camera moved 50 mm and 5 deg, no reference tool, "
         "safety.frame_jump_stop_mm = 0 (the stop rule off)", 0, True, "",
         _camera(False, "--set", "safety.frame_jump_stop_mm=0")),
]


# ---------------------------------------------------------------------------------------------


def calibrate(ctx_work: Path, rig_path: Path, *extra: str, root: Path | None = None) -> Path:
    """One ``tdcr calibrate`` (``extra``: its options) on a lockstep simulator; the bundle's
    folder (under ``root``, default ``ctx_work/calibrations``)."""
    root = root or ctx_work / "calibrations"
    with SimProcess("--lockstep", "--rig", str(rig_path)) as sp:
        cmd = [sys.executable, "-m", "tdcr.cli", "calibrate", "--rig", str(rig_path),
               "--bus", sp.bus, "--tracker-port", sp.pty, "--lockstep", "--no-progress",
               "--out", str(root), *extra]
        done = subprocess.run(cmd, cwd=ROOT, env=_env(), capture_output=True, text=True,
                              timeout=600)
    if done.returncode != 0:
        raise SystemExit(f"benchmarks.faults: the calibration failed ({done.returncode}):\n"
                         f"{done.stderr[-3000:]}")
    return (root / "current").resolve()


#: against a real-time simulator on a shared VM: its replies come from a process of this
#: machine's scheduler (README, "Trying the controller in real time on the emulated rig")
REALTIME_RIG = {"tpdo_timeout_cycles": "15", "heartbeat_timeout_cycles": "25"}


def bench_rig(work: Path, lockstep: bool) -> Path:
    """The shipped rig file as ``work/rig.toml``, with ``REALTIME_RIG`` against a real-time
    simulator (``lockstep`` False); its path."""
    rig_path = work / "rig.toml"
    text = default_rig_path().read_text()
    if not lockstep:
        for key, value in REALTIME_RIG.items():
            text, n = re.subn(rf"(?m)^{key} = \S+", f"{key} = {value}", text)
            assert n == 1, key
    rig_path.write_text(text)
    return rig_path


def run_cases(work: Path, names: list[str] | None = None, bundle: Path | None = None,
              lockstep: bool = True) -> dict[str, Any]:
    """Run the cases (all, or ``names``) in ``work``; the JSON document. ``lockstep`` False:
    against a real-time ``tdcr sim`` (the calibration is still made in lockstep: the rig
    starts in the same state either way)."""
    rig_path = bench_rig(work, lockstep)
    rig = load_rig(rig_path)
    t0 = time.monotonic()
    if bundle is None:
        print("calibrating once (tdcr calibrate on tdcr sim --lockstep) ...", file=sys.stderr,
              flush=True)
        bundle = calibrate(work, rig_path)
    bundle = bundle.resolve()  # the bundle itself, not the root's "current" link
    ctx = Ctx(rig, rig_path, bundle / "calibration.json", bundle, work, lockstep)
    chosen = [c.in_mode(lockstep) for c in CASES if names is None or c.name in names]
    unknown = sorted(set(names or ()) - {c.name for c in CASES})
    if unknown:
        raise SystemExit(f"benchmarks.faults: no such case(s): {', '.join(unknown)}")
    cases: dict[str, Any] = {}
    for i, case in enumerate(chosen, 1):
        print(f"[{i}/{len(chosen)}] {case.name}: {case.fault} ...", file=sys.stderr, flush=True)
        out = work / "runs" / case.name
        shutil.rmtree(out, ignore_errors=True)
        try:
            cases[case.name] = case.run(ctx, case, out)
        except Exception as exc:  # the benchmark's own failure: a row that says so
            cases[case.name] = {"fault": case.fault, "ok": False, "ended_safe": False,
                                "logs_complete": False, "summary_written": False,
                                "recovered": False if case.recoverable else None,
                                "exit_code": None, "expected_exit_code": case.expected_exit,
                                "detected_ms": None, "error": f"{type(exc).__name__}: {exc}"}
        r = cases[case.name]
        print(f"    {'ok' if r['ok'] else 'NOT OK'}: exit {r['exit_code']} "
              f"(want {case.expected_exit}), {r.get('stop_reason')}, detected "
              f"{r['detected_ms']} ms", file=sys.stderr, flush=True)
    return {"machine": machine_info(), "lockstep": lockstep, "loop_period_s": LOOP_S,
            "loops": LOOPS,
            "wall_s": round(time.monotonic() - t0, 1), "cases": cases,
            "all_ok": all(r["ok"] for r in cases.values())}


def _rows(doc: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    rows = []
    for name, r in doc["cases"].items():
        how = r.get("stop_reason") or r.get("error", "")
        if r.get("recovered") is not None:
            how = f"{'recovered' if r['recovered'] else 'NOT recovered'} ({how})"
        tip = r.get("tip_from_straight_mm")
        det = r.get("detected_ms")
        measured = (f"exit {r['exit_code']}; {how}; detected "
                    f"{'-' if det is None else f'{det:.0f} ms'}; safe {r['ended_safe']}, logs "
                    f"{r['logs_complete']}, summary {r['summary_written']}"
                    + ("" if tip is None else f"; tip {tip:.1f} mm from straight")
                    + _tip_errors(r))
        want = f"exit {r['expected_exit_code']}" + (", recovered" if r.get("recovered")
                                                     is not None else ", safe stop")
        rows.append((name, measured, want, "yes" if r["ok"] else "NO"))
    return rows


def _tip_errors(r: dict[str, Any]) -> str:
    """The camera cases' figures: the tip error before and after the move, the jump seen."""
    out = ""
    before, after = r.get("tip_error_before_mm"), r.get("tip_error_after_mm")
    if before:
        out += (f"; tip error (measured / true) before {before['measured']:.2f} / "
                f"{before['true']:.2f} mm")
    if after:
        out += f", after {after['measured']:.2f} / {after['true']:.2f} mm"
    if r.get("max_jump_mm"):
        out += f"; jump {r['max_jump_mm']:.1f} mm"
    return out


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--cases", help="comma-separated case names (default: all "
                                   f"{len(CASES)}: {', '.join(c.name for c in CASES)})")
    p.add_argument("--out", type=Path, help="keep every run's folder here (default: temporary)")
    p.add_argument("--bundle", type=Path, help="use this calibration bundle (skip calibrating)")
    p.add_argument("--realtime", action="store_true",
                   help="against a real-time tdcr sim (default: lockstep, repeatable)")
    args = p.parse_args(argv)
    names = [n.strip() for n in args.cases.split(",")] if args.cases else None
    with tempfile.TemporaryDirectory(prefix="tdcr-faults-") as tmp:
        work = args.out or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        doc = run_cases(work.resolve(), names, args.bundle, lockstep=not args.realtime)
    mode = "lockstep" if doc["lockstep"] else "real time"
    n_ok = sum(r["ok"] for r in doc["cases"].values())
    print_rows(f"fault matrix ({mode}): {n_ok} of {len(doc['cases'])} ok "
               f"({doc['wall_s']:.0f} s)", _rows(doc))
    write_json(args.json, doc)
    return 0 if doc["all_ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
