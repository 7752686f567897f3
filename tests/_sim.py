"""Test helpers for the emulated rig (``tdcr sim``): bring the drives and the tracker up on it,
calibrate on it, start ``tdcr run`` against it. Used by several test modules."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

from simulator.sim_process import SimProcess

ROOT = Path(__file__).resolve().parents[1]


def child_env(**extra: str) -> dict[str, str]:
    """Environment for a child ``python -m ...`` of this project."""
    return dict(os.environ, PYTHONPATH=str(ROOT), **extra)


@contextlib.contextmanager
def rig_up(sp: SimProcess, rig) -> Iterator[tuple]:
    """(drives, tracker client) on the simulator ``sp``: drives brought up and enabled, tracker
    connected; both closed (and the bus shut down) on exit. The caller shuts the drives down
    when it wants a clean stop."""
    from firmware_bridge.epos4 import Epos4Drives
    from firmware_bridge.ndi.client import connect_from_rig
    from firmware_bridge.transport import open_bus_from_url

    bus = open_bus_from_url(sp.bus)
    client = None
    try:
        drives = Epos4Drives(bus, rig)
        drives.bring_up()
        client, _ = connect_from_rig(rig, port=sp.pty)
        yield drives, client
    finally:
        if client is not None:
            client.close()
        bus.shutdown()


def calibrate_on_sim(cwd: Path, rig_path: Path, *extra: str, timeout_s: float = 240.0
                     ) -> subprocess.CompletedProcess:
    """``tdcr calibrate --rig RIG`` run in ``cwd`` as docs/deploy.md says (bundle root
    ``calibrations`` by default) against a fresh ``tdcr sim --lockstep`` on the same rig file."""
    with SimProcess("--lockstep", "--rig", str(rig_path)) as sp:
        cmd = [sys.executable, "-m", "controller.cli", "calibrate", "--rig", str(rig_path),
               "--bus", sp.bus, "--tracker-port", sp.pty, "--lockstep", "--no-progress", *extra]
        return subprocess.run(cmd, cwd=cwd, env=child_env(), capture_output=True, text=True,
                              timeout=timeout_s)


def start_run(sp: SimProcess, out: Path | None, *args: str, cwd: Path = ROOT
              ) -> subprocess.Popen:
    """``tdcr run ARGS`` against the lockstep simulator ``sp``, output folder ``out`` (None: the
    default ``runs/<time>-<rig>-<trajectory>`` under ``cwd``), in its own process (stdout and
    stderr piped, text)."""
    cmd = [sys.executable, "-m", "controller.cli", "run", *args, "--bus", sp.bus,
           "--tracker-port", sp.pty, "--lockstep", "--quiet"]
    if out is not None:
        cmd += ["--out", str(out)]
    return subprocess.Popen(cmd, cwd=cwd, env=child_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
