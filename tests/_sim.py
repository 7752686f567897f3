"""Test helpers for the emulated rig (``tdcr sim``): calibrate on it, start ``tdcr run``
against it (the drives and the tracker come up on it with ``simulator.sim_process.rig_on_sim``).
Used by several test modules."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from calibration.registration import axial_tip_error
from simulator.sim_process import SimProcess
from tdcr.sim_check import TIP_CHECK_BEND_RAD

ROOT = Path(__file__).resolve().parents[1]

#: SDO timeout (s) of a test's canopen client whose emulated drives answer from a thread or a
#: process at normal priority (not a real-time ``tdcr sim``). While the other pytest-xdist worker
#: runs a real-time test, whose processes are SCHED_FIFO, that thread waited longer than the
#: hardware's 0.5 s and canopen's 0.3 s (CI: "SDO write 0x1600:00 failed: no response
#: (timeout)", a clean clone: "No SDO response received"). The timeout itself is tested with
#: a short one (test_epos4_driver's silent drive).
SDO_TIMEOUT_BESIDE_REALTIME_S = 5.0


def child_env(**extra: str) -> dict[str, str]:
    """Environment for a child ``python -m ...`` of this project."""
    return dict(os.environ, PYTHONPATH=str(ROOT), **extra)


def bad_rig(dest: Path) -> Path:
    """The shipped rig file with an out-of-range control rate (``loop.rate_hz = -1``), at
    ``dest``."""
    from controller.rig_config import default_rig_path

    text = default_rig_path().read_text()
    assert text.count("rate_hz = 250.0") == 1
    dest.write_text(text.replace("rate_hz = 250.0", "rate_hz = -1.0"))
    return dest


def tdcr_in_a_fresh_interpreter(commands: list[list[str]], modules: tuple[str, ...]
                                ) -> tuple[list[int], list[str], str]:
    """``tdcr COMMAND ...`` (``tdcr.cli.main``) for each of ``commands`` in one new Python
    process: their exit statuses, which of ``modules`` that process had imported at the end,
    and its stderr."""
    script = ("import json, sys\n"
              "from tdcr.cli import main\n"
              f"codes = [main(c) for c in {commands!r}]\n"
              f"print(json.dumps([codes, [m for m in {list(modules)!r} if m in sys.modules]]))\n")
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=child_env(),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr[-2000:]
    codes, loaded = json.loads(proc.stdout.strip().splitlines()[-1])
    return codes, loaded, proc.stderr


#: the control rate of the lockstep runs whose subject is not the loop's timing. A lockstep
#: tick costs about 1.4 ms of CPU in the controller and as much in the simulator, whatever the
#: rate, so a run at the shipped 250 Hz costs 2.5x the CPU of the same robot time at 100 Hz
#: (measured: the same CC-pretrained circle, 28.4 mm MVDPE at both rates). The calibrations,
#: the real-time runs and the loop's own timing tests keep the shipped rate.
LOCKSTEP_TEST_RATE_HZ = 100.0


def lockstep_rig(dest: Path, src: Path | None = None) -> Path:
    """The rig file ``src`` (default: the shipped one) at ``LOCKSTEP_TEST_RATE_HZ``, written to
    ``dest``; give it to both ``tdcr sim --lockstep --rig`` and ``tdcr run --rig``."""
    from controller.rig_config import default_rig_path, load_rig

    text = (src or default_rig_path()).read_text()
    rate = f"rate_hz = {load_rig(src or default_rig_path()).loop.rate_hz}"
    assert text.count(rate) == 1, rate
    dest.write_text(text.replace(rate, f"rate_hz = {LOCKSTEP_TEST_RATE_HZ}"))
    assert load_rig(dest).loop.rate_hz == LOCKSTEP_TEST_RATE_HZ
    return dest


def calibrate_on_sim(cwd: Path, rig_path: Path, *extra: str, timeout_s: float = 240.0
                     ) -> subprocess.CompletedProcess:
    """``tdcr calibrate --rig RIG`` run in ``cwd`` as docs/deploy.md says (bundle root
    ``calibrations`` by default) against a fresh ``tdcr sim --lockstep`` on the same rig file."""
    with SimProcess("--lockstep", "--rig", str(rig_path)) as sp:
        cmd = [sys.executable, "-m", "tdcr.cli", "calibrate", "--rig", str(rig_path),
               "--bus", sp.bus, "--tracker-port", sp.pty, "--lockstep", "--no-progress", *extra]
        return subprocess.run(cmd, cwd=cwd, env=child_env(), capture_output=True, text=True,
                              timeout=timeout_s)


def start_run(sp: SimProcess, out: Path | None, *args: str, cwd: Path = ROOT
              ) -> subprocess.Popen:
    """``tdcr run ARGS`` against the lockstep simulator ``sp``, output folder ``out`` (None: the
    default ``runs/<time>-<rig>-<trajectory>`` under ``cwd``), in its own process (stdout and
    stderr piped, text). Without ``--rig`` in ``args`` it runs on the simulator's rig file."""
    if sp.rig and "--rig" not in args:
        args = ("--rig", sp.rig, *args)
    cmd = [sys.executable, "-m", "tdcr.cli", "run", *args, "--bus", sp.bus,
           "--tracker-port", sp.pty, "--lockstep", "--quiet"]
    if out is not None:
        cmd += ["--out", str(out)]
    return subprocess.Popen(cmd, cwd=cwd, env=child_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def assert_registration_of_the_built_robot(errs: dict) -> None:
    """The registration of a robot built off its drawing (defaults of [plant]).

    The base origin along B's z sits where the rig file's length and axial marker offset put
    it: neither is observable from the poses, so that part is the length error less the
    axial offset's error (given - true). Across, and in rotation, what is left is the built
    robot's asymmetry (holes off by tenths of a mm and a degree), which a lopsided bend shares
    with a shifted, tilted base: 0.05 mm and 0.11 deg noise-free on the default plant (0.000 for
    the robot as drawn; docs/calibration.md). What the controller feels is the tip: the true tip
    error at the default circle's bend, 0.13 mm noise-free of which 0.06 mm is the axial
    offset's error, is held to the axial part plus 0.3 mm.
    """
    assert errs["pretension_error_mm"] < 0.05, errs
    assert errs["registration_lateral_error_mm"] < 0.3, errs
    expected = errs["length_error_mm"] - errs["marker_axial_error_mm"]
    assert abs(errs["registration_axial_error_mm"] - expected) < 0.2, errs
    assert errs["registration_error_deg"] < 0.25, errs
    axial_part = axial_tip_error(errs["marker_axial_error_mm"], TIP_CHECK_BEND_RAD)[0]
    assert errs["tip_error_xy_mm_at_bend"] < axial_part + 0.3, errs
