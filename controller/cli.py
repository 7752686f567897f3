"""The ``tdcr`` command line.

    tdcr demo  [--rig PATH] [--trajectory NAME] [--loops N]   calibrate + learn on tdcr sim
    tdcr run   [--rig PATH] (--bundle DIR | --calibration F | --calibrate) ...   the controller
    tdcr calibrate [--rig PATH] [--bus URL] [--lockstep] [--out DIR] ...   the calibration bundle
    tdcr sim   [--rig PATH] [--bus URL] [--lockstep]            the emulated rig (drives, tracker)
    tdcr doctor [--rig PATH] [--json PATH|-]                   is this PC ready for the rig?
    tdcr runs [--dir runs] | tdcr report RUN                   recorded runs, paper-style report
    tdcr experiment NAME|all [--repeats 3] [--out DIR]         the paper's experiments on the sim
    tdcr check-rig PATH                                        validate a rig file

Exit codes: 0 success, 1 a crash, 2 bad input (rig file, arguments), 3 a safety stop
(`tdcr run`; its reason is printed); `tdcr experiment`: 1 when a session did not complete.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from controller.rig_config import RigConfigError, load_rig

__all__ = ["main"]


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

    from simulator.demo import run_learning_demo, run_open_loop_demo

    if args.open_loop:
        run_open_loop_demo(load_rig(args.rig), args.trajectory, args.loops or 2)
        return 0
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    run_learning_demo(args.rig, args.trajectory, args.loops or 8)
    return 0


def _cmd_sim(args: argparse.Namespace) -> int:
    from simulator.sim_process import main as sim_main

    return sim_main(args.sim_args)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tdcr", description="tendon-driven continuum robot control")
    sub = p.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="the learning controller on the emulated rig")
    demo.add_argument("--rig", help="rig file (default: the shipped example rig)")
    demo.add_argument("--trajectory", default="circle",
                      help="circle | rectangle | triangle | figure-eight (default circle)")
    demo.add_argument("--loops", type=int, help="loops to run (default 8; open loop 2)")
    demo.add_argument("--open-loop", action="store_true",
                      help="only the CC model open loop on the plant (no protocols, seconds)")
    demo.set_defaults(func=_cmd_demo)
    sim = sub.add_parser("sim", help="run the emulated rig (EPOS4 drives + NDI tracker)",
                         add_help=False)
    sim.add_argument("sim_args", nargs=argparse.REMAINDER)
    sim.set_defaults(func=_cmd_sim)
    chk = sub.add_parser("check-rig", help="validate a rig file and print its summary")
    chk.add_argument("rig", help="rig file")
    chk.set_defaults(func=_cmd_check_rig)
    return p


def _guarded(fn, argv: list[str]) -> int:
    """Run a sub-command; a bad input ends with its message and exit code 2."""
    try:
        return fn(argv)
    except RigConfigError as exc:
        print(f"tdcr: bad rig file: {exc}", file=sys.stderr)
        return 2


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``tdcr``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["sim"]:  # own parsers, so that ``tdcr sim --help`` shows their options
        from simulator.sim_process import main as sim_main

        return _guarded(sim_main, argv[1:])
    if argv[:1] == ["experiment"]:
        from simulator.experiments.cli import main as experiment_main

        return _guarded(experiment_main, argv[1:])
    if argv[:1] == ["run"]:
        from controller.run import main as run_main

        return _guarded(run_main, argv[1:])
    if argv[:1] == ["doctor"]:
        from controller.doctor import main as doctor_main

        return _guarded(doctor_main, argv[1:])
    if argv[:1] in (["runs"], ["report"]):
        from controller.records import report_main, runs_main

        return _guarded(runs_main if argv[0] == "runs" else report_main, argv[1:])
    if argv[:1] == ["calibrate"]:
        from calibration.calibrate import main as calibrate_main

        return _guarded(calibrate_main, argv[1:])
    args = _parser().parse_args(argv)
    try:
        return args.func(args)
    except RigConfigError as exc:
        print(f"tdcr: bad rig file: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("tdcr: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
