"""``tdcr doctor``: is this machine ready to run the rig? Each check with its fix.

    tdcr doctor [--rig PATH] [--json PATH|-] [--offline] [--print-can-setup]

Checks (see :mod:`tdcr.doctor_checks`): the rig's CAN interface (exists, up, bit rate,
transmit queue; for a remote or virtual bus, what it is), the drives answering SDO reads, the
tracker port (a serial device that exists and this user may read and write, or a Vega's
``tcp://HOST:PORT`` that takes a connection), a tracker answering INIT, its tool ROM (the
placeholder refused on a real tracker, where to get the real one said), SCHED_FIFO and
memory locking, PREEMPT_RT, the CPU governor, isolated cores, torch threads. ``--offline``
talks to no device (no SDO, no INIT, no TCP connection). ``--print-can-setup`` prints the
``KEY=value`` words ``deploy/can-up.sh`` applies and exits. Run it before ``tdcr run``, not
during one: its INIT resets the tracker's state (the SDO reads of the drives are harmless).

Exit status: 0 when nothing required is missing (degraded checks only warn), 1 when the CAN bus,
a drive or the tracker is missing, 2 for a bad rig file or a rig without a SocketCAN bus given
to ``--print-can-setup``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from controller.rig_config import RigConfig, RigConfigError, load_rig
from tdcr.doctor_checks import (
    DEGRADED,
    MISSING,
    OK,
    Check,
    can_checks,
    can_setup,
    cpu_checks,
    cpu_latency_check,
    drive_checks,
    kernel_checks,
    realtime_checks,
    reference_checks,
    torch_check,
    tracker_checks,
)

__all__ = ["exit_status", "main", "run_checks"]

_STYLE = {OK: "green", DEGRADED: "yellow", MISSING: "bold red"}


def run_checks(rig: RigConfig, rig_path: str, offline: bool = False) -> list[Check]:
    """Every check in report order; ``offline`` skips the drives and the tracker's INIT."""
    checks = can_checks(rig, rig_path)
    bus_usable = not any(c.blocking for c in checks)
    if not offline:
        checks += drive_checks(rig, rig_path, bus_usable=bus_usable)
    checks += tracker_checks(rig, rig_path, probe=not offline)
    checks += reference_checks(rig)
    checks += realtime_checks(rig, rig_path)
    checks += kernel_checks(rig_path)
    checks.append(cpu_latency_check(rig_path))
    checks += cpu_checks(rig, rig_path)
    checks.append(torch_check())
    return checks


def exit_status(checks: list[Check]) -> int:
    """1 when a required check is missing, else 0."""
    return 1 if any(c.blocking for c in checks) else 0


def _print_table(checks: list[Check], rig: RigConfig, rig_path: str) -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    t = Table(title=f"tdcr doctor: rig {rig.name!r} ({rig_path})", show_lines=True)
    for col in ("check", "status", "found", "fix"):
        t.add_column(col, overflow="fold")
    for c in checks:
        status = c.status + (" (required)" if c.required and c.status != OK else "")
        t.add_row(c.name, f"[{_STYLE[c.status]}]{status}[/]", escape(c.detail), escape(c.fix))
    console = Console(width=max(Console().width, 120))
    console.print(t)
    missing = [c.name for c in checks if c.blocking]
    degraded = [c.name for c in checks if c.status == DEGRADED]
    if missing:
        console.print(f"[bold red]not ready[/]: missing {', '.join(missing)}")
    else:
        console.print("[green]ready[/]" + (f" (degraded: {', '.join(degraded)})"
                                           if degraded else ""))


def main(argv: list[str] | None = None) -> int:
    """CLI of ``tdcr doctor`` / ``python -m tdcr.doctor``."""
    p = argparse.ArgumentParser("tdcr doctor", description=__doc__.splitlines()[0])
    p.add_argument("--rig", help="rig file (default: the shipped example rig)")
    p.add_argument("--json", metavar="PATH|-", help="also write the checks as JSON (- : stdout, "
                   "instead of the table)")
    p.add_argument("--offline", action="store_true",
                   help="do not talk to the drives or the tracker")
    p.add_argument("--print-can-setup", action="store_true",
                   help="print CHANNEL= KIND= BITRATE= TXQUEUELEN= for deploy/can-up.sh, exit")
    args = p.parse_args(argv)
    try:
        rig = load_rig(args.rig)
    except RigConfigError as exc:
        print(f"tdcr doctor: bad rig file: {exc}", file=sys.stderr)
        return 2
    rig_path = args.rig or rig.source
    logging.getLogger("canopen").setLevel(logging.CRITICAL)  # failures are reported as checks
    if args.print_can_setup:
        try:
            print(can_setup(rig).shell())
        except ValueError as exc:
            print(f"tdcr doctor: {rig_path}: {exc}", file=sys.stderr)
            return 2
        return 0
    checks = run_checks(rig, rig_path, offline=args.offline)
    status = exit_status(checks)
    if args.json:
        doc = {"rig": rig.name, "rig_path": rig_path, "ready": status == 0,
               "checks": [c.as_dict() for c in checks]}
        text = json.dumps(doc, indent=2) + "\n"
        if args.json == "-":
            sys.stdout.write(text)
            return status
        from controller.records.atomic_io import atomic_write_text

        atomic_write_text(Path(args.json), text)
    _print_table(checks, rig, rig_path)
    return status


if __name__ == "__main__":
    raise SystemExit(main())
