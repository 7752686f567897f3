"""The ``tdcr`` command line.

    tdcr demo  [--rig PATH] [--trajectory NAME] [--loops N]   calibrate + learn on tdcr sim
    tdcr run   [--rig PATH] (--bundle DIR | --calibration F | --calibrate) ...   the controller
    tdcr calibrate [--rig PATH] [--bus URL] [--lockstep] [--out DIR] ...   the calibration bundle
    tdcr sim   [--rig PATH] [--bus URL] [--lockstep]            the emulated rig (drives, tracker)
    tdcr doctor [--rig PATH] [--json PATH|-]                   is this PC ready for the rig?
    tdcr runs [--dir runs] | tdcr report RUN                   recorded runs, paper-style report
    tdcr experiment NAME|all [--repeats 3] [--out DIR]         the paper's experiments on the sim
    tdcr check-rig PATH                                        validate a rig file
    tdcr --version                                             the installed package version

Exit codes: 0 success, 1 a crash, 2 bad input (rig file, arguments), 3 a safety stop
(`tdcr run`; its reason is printed); `tdcr experiment`: 1 when a session did not complete.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence

from controller.rig_config import RigConfigError, load_rig

__all__ = ["COMMANDS", "main", "version"]

#: Commands with a parser of their own: name -> (one-line help, "module:function").
#: ``tdcr NAME ARGS`` calls ``function(ARGS)``, so that ``tdcr NAME --help`` shows its options.
_DELEGATED: dict[str, tuple[str, str]] = {
    "run": ("track a path with the learning controller (the rig or tdcr sim)",
            "tdcr.run_args:main"),
    "calibrate": ("zeroing, tracker registration, training: a calibration bundle",
                  "calibration.calibrate:main"),
    "sim": ("the emulated rig: EPOS4 drives on a CAN bus, NDI tracker on a pty",
            "simulator.sim_process:main"),
    "doctor": ("is this PC ready for the rig? (bus, tracker, permissions, RT)",
               "tdcr.doctor:main"),
    "runs": ("list the recorded run folders", "tdcr.runs:runs_main"),
    "report": ("one recorded run in the paper's terms", "tdcr.runs:report_main"),
    "experiment": ("the paper's experiments on the emulated rig, with a report",
                   "tdcr.experiments.cli:main"),
}
#: Every command of ``tdcr`` in the order ``tdcr --help`` lists them.
COMMANDS = ("demo", "run", "calibrate", "sim", "doctor", "runs", "report", "experiment",
            "check-rig")


def version() -> str:
    """The installed ``tdcr-control`` version ("unknown" when run from a bare checkout)."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("tdcr-control")
    except PackageNotFoundError:
        return "unknown"


def _cmd_check_rig(args: argparse.Namespace) -> int:
    rig = load_rig(args.rig)
    r, d = rig.robot, rig.drives
    print(f"{rig.source}: rig {rig.name!r} is valid")
    print(f"  robot: s = {r.length_mm:g} mm, D = {r.tendon_radius_mm:g} mm, "
          f"{r.disk_count} disks every {r.disk_spacing_mm:g} mm")
    print(f"  drives: nodes {list(d.node_ids)}, {d.counts_per_mm:.1f} counts/mm, "
          f"limits [{d.position_min_mm:g}, {d.position_max_mm:g}] mm")
    print(f"  bus: {rig.bus.interface} {rig.bus.channel}; tracker: {rig.tracker.port}; "
          f"loop {rig.loop.rate_hz:g} Hz")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    import logging

    from tdcr.demo import run_learning_demo, run_open_loop_demo

    if args.open_loop:
        run_open_loop_demo(load_rig(args.rig), args.trajectory, args.loops or 2)
        return 0
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    run_learning_demo(args.rig, args.trajectory, args.loops or 8)
    return 0


#: delegated commands whose rig file is checked before their module is imported (torch, scipy:
#: 1-3 s), so that a typo in it is refused at once; ``tdcr run`` checks its own (with ``--set``,
#: and writes the refusal to its run folder: tdcr.run_args)
RIG_CHECKED_FIRST = ("calibrate", "sim")


def _rig_argument(argv: list[str]) -> str | None:
    """The ``--rig PATH`` (or ``--rig=PATH``) of a command's arguments, None without one."""
    for i, arg in enumerate(argv):
        if arg == "--rig" and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith("--rig="):
            return arg.partition("=")[2]
    return None


def _delegated(target: str) -> Callable[[list[str]], int]:
    """The ``main(argv)`` of a delegated command, imported only when it runs."""
    module, _, function = target.partition(":")
    return getattr(importlib.import_module(module), function)


def _parser() -> argparse.ArgumentParser:
    helps = {name: text for name, (text, _) in _DELEGATED.items()}
    helps["demo"] = "the quick start's demo: calibrate tdcr sim, learn online on it"
    helps["check-rig"] = "validate a rig file and print its summary"
    table = "\n".join(f"  {name:<11} {helps[name]}" for name in COMMANDS)
    p = argparse.ArgumentParser(
        prog="tdcr", usage="tdcr [-h] [--version] COMMAND [ARGS ...]",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=f"tendon-driven continuum robot control\n\ncommands:\n{table}",
        epilog="`tdcr COMMAND --help` shows a command's options.\n"
               "Exit codes: 0 success, 1 a crash, 2 bad input, 3 a safety stop.")
    p.add_argument("--version", action="version", version=f"tdcr-control {version()}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND",
                           help=argparse.SUPPRESS)
    for name in COMMANDS:
        if name == "demo":
            demo = sub.add_parser("demo", help=helps[name])
            demo.add_argument("--rig", help="rig file (default: the shipped example rig)")
            demo.add_argument("--trajectory", default="circle",
                              help="circle | rectangle | triangle | figure-eight (default circle)")
            demo.add_argument("--loops", type=int, help="loops to run (default 8; open loop 2)")
            demo.add_argument("--open-loop", action="store_true",
                              help="only the CC model open loop on the plant (no protocols, "
                                   "seconds)")
            demo.set_defaults(func=_cmd_demo)
        elif name == "check-rig":
            chk = sub.add_parser("check-rig", help=helps[name])
            chk.add_argument("rig", help="rig file")
            chk.set_defaults(func=_cmd_check_rig)
        else:  # listed here; parsed by the command itself (see main)
            sub.add_parser(name, help=helps[name], add_help=False)
    return p


def _bad_rig_file(exc: RigConfigError) -> int:
    """Say which rig file is bad and why; the exit status of bad input (2)."""
    print(f"tdcr: bad rig file: {exc}", file=sys.stderr)
    return 2


def _guarded(fn: Callable[[list[str]], int], argv: list[str]) -> int:
    """Run a sub-command; a bad input ends with its message and exit code 2."""
    try:
        return fn(argv)
    except RigConfigError as exc:
        return _bad_rig_file(exc)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``tdcr``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] and argv[0] in _DELEGATED:  # own parsers: ``tdcr run --help`` shows theirs
        rest = argv[1:]
        rig = _rig_argument(rest)
        if argv[0] in RIG_CHECKED_FIRST and rig is not None and not {"-h", "--help"} & set(rest):
            try:
                load_rig(rig)
            except RigConfigError as exc:
                return _bad_rig_file(exc)
        return _guarded(_delegated(_DELEGATED[argv[0]][1]), rest)
    args = _parser().parse_args(argv)
    try:
        return args.func(args)
    except RigConfigError as exc:
        return _bad_rig_file(exc)
    except KeyboardInterrupt:
        print("tdcr: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
