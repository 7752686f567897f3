"""The command line of ``tdcr run``: its arguments, exit codes and the checks that need no
torch (the rig file, ``--set``, the trajectory's sizes).

``main`` refuses a bad rig file or argument before it imports the controller (torch, the
learner, the drives: 3-4 s), so that a typo costs a fraction of a second; the run itself is
``tdcr.run.run``. Exit status (``tdcr.exit_status.EXIT_CODES``): 0 the run completed; 4 stopped
by SIGINT / SIGTERM; 3 a safety stop; 2 bad input; 1 a crash.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path

from controller.loop.safety import StopReason
from controller.model_names import DEFAULT_INVERSE_MODEL, INVERSE_MODEL_NAMES
from controller.path_file import is_path_file
from controller.rig_config import RigConfigError, load_rig, overrides_from_assignments
from controller.trajectories import DEFAULT_LOOPS
from tdcr.exit_status import (
    EXIT_BAD_INPUT,
    EXIT_CODES,
    EXIT_CRASH,
    EXIT_OPERATOR_STOP,
    EXIT_SAFETY_STOP,
    exit_code,
    write_refusal,
)
from tdcr.runs import run_dir_name

__all__ = ["main", "parse_trajectory_size", "parse_trajectory_spec"]

#: what ``tdcr run --help`` says it is
DESCRIPTION = ("``tdcr run``: the controller a lab runs, learning online while it tracks a "
               "trajectory.")


def parse_trajectory_spec(text: str) -> tuple[str, dict[str, float]]:
    """``"circle:diameter_mm=80"`` -> ``("circle", {"diameter_mm": 80.0})`` (``--trajectory``
    with sizes; several as ``rectangle:width_mm=120,height_mm=80``). A path file or a plain
    name comes back with no sizes. ValueError names a malformed size."""
    if is_path_file(text) or ":" not in text:
        return text, {}
    name, _, sizes = text.partition(":")
    items = [item for item in sizes.split(",") if item.strip()]
    if not items:
        raise ValueError(f"--trajectory {text!r}: no size after ':' (e.g. circle:diameter_mm=80)")
    try:
        return name.strip(), parse_trajectory_size(items)
    except ValueError as exc:
        raise ValueError(str(exc).replace("--trajectory-size", f"--trajectory {name.strip()}:",
                                          1)) from None


def parse_trajectory_size(items: list[str] | tuple[str, ...]) -> dict[str, float]:
    """``["diameter_mm=90"]`` -> ``{"diameter_mm": 90.0}`` (``--trajectory-size``); the keys
    are checked by ``make_trajectory``. ValueError names a malformed item."""
    out: dict[str, float] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not sep or not key or not math.isfinite(value) or key == "loop_period_s":
            raise ValueError(f"--trajectory-size {item!r}: expected KEY=MM with a size key of "
                             "the trajectory (e.g. diameter_mm=90; the loop period has "
                             "--loop-period-s)")
        out[key] = value
    return out


def _unique(path: Path) -> Path:
    """``path``, or ``path-2``, ``path-3`` ... when it exists (two runs in one second)."""
    candidate, n = path, 1
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.name}-{n}")
    return candidate


def main(argv: list[str] | None = None) -> int:
    """CLI of ``tdcr run``."""
    p = argparse.ArgumentParser(
        "tdcr run", description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="exit status:\n" + "\n".join(f"  {k}  {v}" for k, v in EXIT_CODES.items()))
    p.add_argument("--rig", help="rig file (default: the shipped example rig)")
    p.add_argument("--bundle", type=Path, help="calibration bundle from tdcr calibrate (its "
                   "folder, or the --out folder whose 'current' bundle is used)")
    p.add_argument("--calibration", type=Path, help="calibration.json (e.g. in a bundle)")
    p.add_argument("--calibrate", action="store_true",
                   help="calibrate now (pre-flight, zeroing, registration) before the run")
    p.add_argument("--trajectory",
                   help="a built-in shape (circle, rectangle, triangle, figure-eight), with "
                        "sizes as circle:diameter_mm=80 or rectangle:width_mm=120,height_mm=80"
                        ", or a path file, .csv or .json, closed or open (controller/"
                        "path_file.py; examples/); default: the circle")
    p.add_argument("--igtl", metavar="[HOST:]PORT",
                   help="serve OpenIGTLink on PORT (127.0.0.1; another address only when "
                        "HOST is named) and track the targets a client streams there "
                        "(Target, TRANSFORM or POINT) instead of a path; docs/igtl.md")
    p.add_argument("--trajectory-size", action="append", default=[], metavar="KEY=MM",
                   help="a size of the trajectory in mm (repeatable): circle diameter_mm, "
                        "rectangle width_mm and height_mm, triangle side_mm, figure-eight "
                        "width_mm and height_mm; default: the paper's sizes")
    p.add_argument("--loops", type=int, help=f"loops of a closed path (default "
                   f"{DEFAULT_LOOPS}); an open path runs once")
    p.add_argument("--loop-period-s", type=float, help="time per loop (default 20 s)")
    p.add_argument("--weights", type=Path, help="initial weights (safetensors); default: the "
                   "paper's de novo start (one epoch on 100 CC samples)")
    p.add_argument("--model", default=DEFAULT_INVERSE_MODEL, choices=INVERSE_MODEL_NAMES,
                   help="the de novo model when no --weights are given (default "
                        f"{DEFAULT_INVERSE_MODEL}: CCMINN with the pull input, docs/models.md; "
                        "ccminn: the paper's input; fnn: the paper's baseline)")
    p.add_argument("--no-learning", action="store_true", help="application mode only")
    p.add_argument("--bus", help="bus URL, overriding the rig file (e.g. from tdcr sim)")
    p.add_argument("--tracker-port", help="tracker serial port or tcp://HOST:PORT (a Vega), "
                   "overriding the rig file")
    p.add_argument("--lockstep", action="store_true",
                   help="the bus is a tdcr sim --lockstep: each SYNC is one cycle")
    p.add_argument("--out", type=Path, help="output folder (default runs/<time>)")
    p.add_argument("--quiet", action="store_true", help="no live view")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a rig value for this run (repeatable; saved to the run "
                        "folder as rig_overrides.json), e.g. safety.out_of_travel=clamp")
    p.add_argument("--closed-loop", action="store_true",
                   help="correct the feed-forward with tracker feedback through the forward "
                        "model's Jacobian ([feedback] in the rig file); needs --fkm")
    p.add_argument("--fkm", type=Path, help="forward model file (safetensors) for --closed-loop")
    p.add_argument("--stop-after-application", type=int, default=0, metavar="N",
                   help="end the run after N loops in application mode (the paper's open-loop "
                        "run after learning; --loops stays the limit); default 0: all loops")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    try:
        overrides = overrides_from_assignments(args.set)
        rig = load_rig(args.rig, overrides=overrides)
    except RigConfigError as exc:
        print(f"tdcr run: bad rig file: {exc}", file=sys.stderr)
        write_refusal(args.out, f"bad rig file: {exc}")
        return EXIT_BAD_INPUT

    try:
        trajectory, size = (parse_trajectory_spec(args.trajectory) if args.trajectory
                            else (None, {}))
        given = parse_trajectory_size(args.trajectory_size)
        twice = sorted(set(size) & set(given))
        if twice:
            raise ValueError(f"{twice[0]} is given both in --trajectory {args.trajectory!r} "
                             "and in --trajectory-size")
        size.update(given)
    except ValueError as exc:
        print(f"tdcr run: {exc}", file=sys.stderr)
        write_refusal(args.out, str(exc))
        return EXIT_BAD_INPUT
    # the checks above need no torch: a typo is refused at once, the rest imports now
    from tdcr.run import INPUT_ERRORS, RunOptions, _print_summary, run

    label = trajectory or ("igtl" if args.igtl else "circle")
    out = args.out or _unique(Path("runs") / run_dir_name(
        rig.name, Path(label).stem if is_path_file(label) else label))
    opts = RunOptions(rig=rig, out=out, trajectory=trajectory, trajectory_size=size,
                      loops=args.loops,
                      loop_period_s=args.loop_period_s, weights=args.weights,
                      calibration=args.calibration, bundle=args.bundle,
                      calibrate=args.calibrate,
                      learning=not args.no_learning, bus=args.bus,
                      tracker_port=args.tracker_port, lockstep=args.lockstep,
                      quiet=args.quiet, seed=args.seed,
                      stop_after_application_loops=args.stop_after_application,
                      model=args.model, closed_loop=args.closed_loop, fkm=args.fkm,
                      rig_overrides=overrides, igtl=args.igtl)

    try:
        summary = run(opts)
    except INPUT_ERRORS as exc:
        print(f"tdcr run: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    _print_summary(summary)
    print(f"run folder: {out}")
    reason = StopReason[summary["stop"]["reason"]]
    code = exit_code(reason)
    if code == EXIT_SAFETY_STOP:
        print(f"tdcr run: safety stop: {summary['stop']['text']} (exit status {code})",
              file=sys.stderr)
    elif code == EXIT_CRASH:
        print(f"tdcr run: {summary['stop']['text']} (exit status {code}; the robot was "
              "stopped and disabled)", file=sys.stderr)
    elif code == EXIT_OPERATOR_STOP:
        print(f"tdcr run: stopped: {summary['stop']['text']} (exit status {code})",
              file=sys.stderr)
    return code


if __name__ == "__main__":
    raise SystemExit(main())
