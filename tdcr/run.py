"""``tdcr run``: the controller a lab runs, learning online while it tracks a trajectory.

    tdcr run [--rig PATH] (--bundle DIR | --calibration FILE | --calibrate) [--trajectory circle]
             [--trajectory-size diameter_mm=120] [--loops 10]
             [--weights FILE | --pretrain] [--no-learning] [--bus URL] [--tracker-port PATH]
             [--lockstep] [--out DIR] [--quiet] [--closed-loop --fkm FILE]

Order of work: the inverse model is prepared first (loaded, or the paper's de novo start: one
epoch on 100 constant-curvature samples; scripted and warmed up) and the learner process started,
because the drives expect SYNC and the master heartbeat without pause once they are enabled;
then the drives are brought up, the tracker starts, the calibration is loaded (or made now), and
the loop thread runs. ``--bundle`` (from ``tdcr calibrate``) gives the calibration and, unless
``--weights`` is given, the initial weights; a bundle that fails its checksums or is for another
rig geometry is refused before anything starts. The main thread shows the live view and turns
SIGINT / SIGTERM into a stop: ramp to the straight pose, disable the drives, flush the run log.

Everything the run produces goes to ``--out`` (default ``runs/YYYYmmdd-HHMMSS-<rig>-<trajectory>``):
``rig.toml`` (the rig file used), ``run_log.csv``, ``can.log`` (every CAN frame sent and
received, ``candump -L`` format: :mod:`firmware_bridge.can_log`), ``summary.json``,
``calibration.json`` (when made now), ``weights_final.safetensors``; ``tdcr runs`` lists them,
``tdcr report`` reports one.

Exit status (:data:`EXIT_CODES`): 0 the run completed or was stopped by SIGINT / SIGTERM; 3 a
safety stop (its reason on stderr and in summary.json); 2 bad input (rig file, arguments,
bundle, calibration, weights, bus address); 1 a crash (an unexpected error, traceback on stderr).
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from calibration.bundle import BundleError, load_bundle
from calibration.calibrate import zero_and_register
from calibration.latency import with_measured_latency
from calibration.preflight import run_preflight
from calibration.result import CalibrationError, CalibrationResult
from calibration.rig_io import RigIO
from calibration.train import pretrain_de_novo
from controller.learning.learner import LearnerHandle, LearnerOptions
from controller.learning.online_training import TrainerSpec
from controller.loop.control_loop import ControlLoop
from controller.loop.feedback import FeedbackCorrector
from controller.loop.realtime import helper_priority, prepare_process
from controller.loop.safety import StopReason
from controller.loop.timing import GcPause, realtime_setup
from controller.loop.tip_filter import Registration
from controller.models import script_and_warm
from controller.models.fkm_file import load_fkm
from controller.models.weights import WeightsError, model_from_file, save_weights
from controller.records.atomic_io import atomic_write_bytes, atomic_write_json
from controller.records.run_log import RunLog
from controller.rig_config import RigConfig, RigConfigError, load_rig, overrides_from_assignments
from controller.trajectories import TrajectoryError, make_trajectory
from firmware_bridge.can_log import CanLog, LoggedBus, channel_name
from firmware_bridge.epos4 import Epos4Drives
from firmware_bridge.ndi.client import connect_from_rig
from firmware_bridge.transport import (
    BadBusUrl,
    NonLocalRemoteRefused,
    open_bus_from_rig,
    open_bus_from_url,
    parse_bus_url,
)
from tdcr.runs import run_dir_name

__all__ = ["EXIT_CODES", "RunInputError", "RunOptions", "main", "parse_trajectory_size",
           "prepare_model", "run"]

log = logging.getLogger("tdcr.run")

USER_STOPS = (StopReason.RUN_COMPLETE, StopReason.SIGINT, StopReason.SIGTERM)
EXIT_OK, EXIT_CRASH, EXIT_BAD_INPUT, EXIT_SAFETY_STOP = 0, 1, 2, 3
EXIT_CODES = {EXIT_OK: "run complete, or stopped by SIGINT / SIGTERM",
              EXIT_CRASH: "crash: an unexpected error (traceback on stderr)",
              EXIT_BAD_INPUT: "bad input: rig file, arguments, bundle, calibration, weights, bus",
              EXIT_SAFETY_STOP: "safety stop (drive fault, lost link, tracker lost, model "
                                "output...): its reason on stderr and in summary.json"}


class RunInputError(ValueError):
    """The options of a run contradict each other (the message says which)."""


@dataclass
class RunOptions:
    """What ``tdcr run`` was asked to do (see the module docstring)."""

    rig: RigConfig
    out: Path
    trajectory: str = "circle"
    #: the trajectory's sizes in mm (controller.trajectories.make_trajectory's keywords, e.g.
    #: diameter_mm); empty: its default size
    trajectory_size: dict[str, float] = field(default_factory=dict)
    loops: int = 10
    loop_period_s: float | None = None
    weights: Path | None = None
    calibration: Path | None = None
    bundle: Path | None = None
    calibrate: bool = False
    learning: bool = True
    bus: str | None = None
    tracker_port: str | None = None
    lockstep: bool = False
    quiet: bool = False
    seed: int = 0
    stop_after_application_loops: int = 0
    model: str = "ccminn"
    rig_overrides: dict[str, Any] | None = None  # --set values over the rig file (recorded)
    closed_loop: bool = False  # tracker feedback through the forward model (loop.feedback)
    fkm: Path | None = None  # the forward model for closed_loop (controller.models.fkm_file)


def prepare_model(rig: RigConfig, weights: Path | None, seed: int = 0,
                  model_name: str = "ccminn"):
    """The live inverse model: (eager module, scripted module, numpy view of its weights, text).

    From ``weights`` (safetensors, checked against the rig), else the paper's de novo start:
    ``model_name`` (CCMINN, or the FNN baseline) pretrained for one epoch on 100
    constant-curvature samples.
    """

    s, D = rig.robot.length_mm, rig.robot.tendon_radius_mm
    if weights is not None:
        model, wf = model_from_file(weights, s, D)
        source = f"weights {wf.path} ({wf.architecture})"
    else:
        model, loss = pretrain_de_novo(rig, seed, model_name)
        source = (f"{model_name.upper()} pretrained on 100 CC samples (one epoch, "
                  f"MAPE {loss:.3f} %)")
    example = torch.tensor([[30.0, -20.0]], dtype=torch.float32)
    scripted = script_and_warm(model, example)
    return model, scripted, model.flat.detach().numpy(), source


def run(opts: RunOptions) -> dict[str, Any]:
    """Run the controller; returns the summary (also written to ``out/summary.json``)."""

    rig = opts.rig
    out = opts.out
    out.mkdir(parents=True, exist_ok=True)
    started_at = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    if rig.source and Path(rig.source).is_file():  # the configuration this run used

        atomic_write_bytes(out / "rig.toml", Path(rig.source).read_bytes())
    if opts.rig_overrides:
        atomic_write_json(out / "rig_overrides.json", opts.rig_overrides)
    given = [n for n, v in (("--bundle", opts.bundle), ("--calibration", opts.calibration),
                            ("--calibrate", opts.calibrate)) if v]
    if len(given) != 1:
        raise RunInputError("give one of --bundle DIR or --calibration FILE (from tdcr calibrate) "
                         f"or --calibrate, not {' and '.join(given) or 'none'}")
    calib = CalibrationResult.load(opts.calibration, rig) if opts.calibration else None
    weights_path = opts.weights
    if opts.bundle is not None:

        bundle = load_bundle(opts.bundle, rig)
        calib = bundle.calibration
        if weights_path is None:
            weights_path = bundle.weights_path
        log.info("bundle %s", bundle.path)
    size: dict[str, float] = dict(opts.trajectory_size)
    if opts.loop_period_s is not None:
        size["loop_period_s"] = opts.loop_period_s
    traj = make_trajectory(opts.trajectory, **size)

    corrector = _prepare_corrector(opts)
    model, scripted, weights, source = prepare_model(rig, weights_path, opts.seed, opts.model)
    log.info("model: %s", source)
    learner = None
    if opts.learning:
        spec = TrainerSpec.from_rig(rig, model_name=type(model).__name__.lower(),
                                    path_xy=tuple((float(x), float(y)) for x, y in traj.points))
        learner = LearnerHandle(spec, weights.copy(),
                                LearnerOptions(pool_capacity=rig.learning.pool_capacity))
        learner.start(wait=True)
    memory_locked = False
    if not opts.lockstep:  # threads started from here on inherit it (the loop raises its own)

        helper_priority()
        memory_locked = prepare_process()  # the slow, process-wide part, before bring-up
    bus = open_bus_from_url(opts.bus, rig.bus.bitrate) if opts.bus else open_bus_from_rig(rig.bus)
    client = None
    drives = None
    can_log = None
    try:
        can_log = _open_can_log(out, opts)
        bus = LoggedBus(bus, can_log)  # every frame of the drives' bus into can.log
        drives = Epos4Drives(bus, rig, lockstep=opts.lockstep)
        drives.bring_up()
        client, _ = connect_from_rig(rig, port=opts.tracker_port)
        if calib is None:
            io = RigIO(drives, client, rig, lockstep=opts.lockstep)
            run_preflight(io).raise_if_failed()
            zero, reg = zero_and_register(io, rig)
            calib = CalibrationResult.of(rig, zero, reg)
            calib.save(out / "calibration.json")
            log.info("calibrated: registration residual %.3f mm",
                     reg.residual_rms_mm)
        run_rig, latency_note = with_measured_latency(rig, calib.registration)
        log.info("%s", latency_note)
        run_log = RunLog(out / "run_log.csv")
        loop = ControlLoop(run_rig, drives, client, scripted, weights, calib.zero_mm,
                           Registration.from_calibration(calib.registration), traj, opts.loops,
                           learner=learner, learning=opts.learning, lockstep=opts.lockstep,
                           run_log=run_log,
                           stop_after_application_loops=opts.stop_after_application_loops,
                           corrector=corrector)
        result = _run_loop_thread(loop, opts, memory_locked)
    finally:
        if client is not None:
            client.close()
        if drives is not None and not drives.safe_state:
            try:
                drives.shutdown()
            except Exception as exc:  # already shut down by the loop, or the bus is gone
                log.debug("shutdown: %s", exc)
        if drives is not None:
            drives.stop_heartbeat()  # shutdown() stopped it; a safe-state exit did not call it
        bus.shutdown()
        if can_log is not None:
            try:
                can_log.close()
            except RuntimeError as exc:  # CanLogError: the summary says the log is incomplete
                log.error("%s", exc)
        if learner is not None:
            learner.close()
    save_weights(out / "weights_final.safetensors", model,
                 extra={"source": source, "versions": str(len(result.weights_versions))})
    summary = _summary(opts, traj, result, source)
    summary["started_at"] = started_at
    summary["length_mm"] = rig.robot.length_mm
    summary["tracker_latency_s"] = run_rig.tracker.latency_s
    summary["tracker_latency"] = latency_note
    summary["can_log"] = can_log.stats()
    atomic_write_json(out / "summary.json", summary)
    return summary


def _open_can_log(out: Path, opts: RunOptions):
    """``out/can.log`` for the drives' bus, lines named by its interface (see can_log)."""

    spec = parse_bus_url(opts.bus) if opts.bus else opts.rig.bus
    return CanLog(out / "can.log", channel_name(spec.interface, spec.channel))


def _run_loop_thread(loop, opts: RunOptions, memory_locked: bool = False):
    """The loop in its own thread; the main thread watches signals and shows the view.
    ``memory_locked``: mlockall was done already (prepare_process), not again in the loop."""

    box: dict[str, Any] = {}

    def body() -> None:
        if not opts.lockstep:
            lc = opts.rig.loop
            realtime_setup(cpu=None if lc.cpu < 0 else lc.cpu, priority=lc.rt_priority,
                           lock_memory=not memory_locked)
        with GcPause(min_slack_s=opts.rig.loop.gc_min_slack_ms * 1e-3) as gc_pause:
            loop.gc = None if opts.lockstep else gc_pause
            try:
                box["result"] = loop.run()
            except BaseException as exc:  # the loop's own stop paths did not catch it
                box["error"] = exc

    def on_signal(signum: int, _frame: Any) -> None:
        reason = StopReason.SIGINT if signum == signal.SIGINT else StopReason.SIGTERM
        loop.request_stop(reason, f"signal {signal.Signals(signum).name}")

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    thread = threading.Thread(target=body, name="control-loop")
    thread.start()
    try:
        _live_view(loop, thread, opts.quiet)
    finally:
        thread.join()
        for s, h in old.items():
            signal.signal(s, h)
    if "error" in box:
        raise box["error"]
    return box["result"]


def _live_view(loop, thread: threading.Thread, quiet: bool) -> None:
    """Mode, error per loop, weights version and loop statistics, 4 times a second."""
    if quiet or not sys.stdout.isatty():
        while thread.is_alive():
            thread.join(0.25)
        return
    from rich.live import Live
    from rich.table import Table

    def view() -> Table:
        st = loop.status
        t = Table(title="tdcr run", show_header=False)
        t.add_row("time", f"{st.t_s:8.1f} s   tick {st.tick}")
        t.add_row("loop", f"{st.loop_index} of {loop.loops}")
        t.add_row("mode", st.mode.name.lower())
        t.add_row("last loop RMVDPE", f"{st.last_rmvdpe_pct:.3f} %")
        t.add_row("weights version", str(st.weights_version))
        t.add_row("overruns", str(st.overruns))
        t.add_row("tracker", "LOST" if st.tracker_lost else "ok")
        if st.learner_restarts:
            t.add_row("learner restarts", str(st.learner_restarts))
        if st.stopping:
            t.add_row("stopping", st.stopping)
        return t

    with Live(view(), refresh_per_second=4) as live:
        while thread.is_alive():
            thread.join(0.25)
            live.update(view())


def _prepare_corrector(opts: RunOptions):
    """Closed-loop mode: the feedback corrector on the forward model ``opts.fkm`` (checked
    against the rig's geometry), else None. Refuses --closed-loop without --fkm and back."""
    if opts.closed_loop and opts.fkm is None:
        raise RunInputError("--closed-loop needs --fkm FILE: a forward model fitted with "
                            "calibration.fkm_data and saved with "
                            "controller.models.fkm_file.save_fkm")
    if not opts.closed_loop:
        if opts.fkm is not None:
            raise RunInputError("--fkm is only used with --closed-loop")
        return None

    rig = opts.rig
    fkm = load_fkm(opts.fkm, rig.robot.length_mm, rig.robot.tendon_radius_mm)
    log.info("closed-loop mode: forward model %s (%d hidden units)", opts.fkm, fkm.hidden)
    return FeedbackCorrector.from_rig(rig, fkm)


def _summary(opts: RunOptions, traj, result, source: str) -> dict[str, Any]:
    loops = [{"loop": r.index + 1, "mvdpe_mm": r.metrics.mvdpe_mm,
              "rmvdpe_pct": r.metrics.rmvdpe_pct, "max_vdpe_mm": r.metrics.max_vdpe_mm,
              "mvdpe_3d_mm": r.metrics.mvdpe_3d_mm, "mode_before": r.mode_before.name,
              "mode_after": r.mode_after.name, "excited": r.excited,
              "model_mvdpe_mm": r.model_mvdpe_mm, "model_max_vdpe_mm": r.model_max_vdpe_mm}
             for r in result.loops]
    first = loops[0] if loops else None
    last = loops[-1] if loops else None
    reduction = (100.0 * (1.0 - last["rmvdpe_pct"] / first["rmvdpe_pct"])
                 if first and last and first["rmvdpe_pct"] > 0 else math.nan)
    return {
        "rig": opts.rig.name, "trajectory": traj.name, "points_per_loop": traj.n_points,
        "trajectory_size": dict(opts.trajectory_size), "loop_period_s": traj.loop_period_s,
        "model": source, "learning": opts.learning, "lockstep": opts.lockstep,
        "closed_loop": opts.closed_loop, "fkm": str(opts.fkm) if opts.fkm else None,
        "feedback": result.feedback_counts,
        "stop": {"reason": result.stop.reason.name, "action": result.stop.action.name,
                 "detail": result.stop.detail, "text": str(result.stop)},
        "loops": loops,
        "first_loop_rmvdpe_pct": first["rmvdpe_pct"] if first else None,
        "last_loop_rmvdpe_pct": last["rmvdpe_pct"] if last else None,
        "rmvdpe_reduction_pct": reduction,
        "application_mode_reached": any(r["mode_after"] == "APPLICATION" for r in loops),
        "weights_versions": [{"version": v, "t_s": t} for v, t in result.weights_versions],
        "learner_restarts": result.learner_restarts, "ticks": result.ticks,
        "overruns": result.overruns, "lateness_us": result.lateness_us,
        "compute_us": result.compute_us, "overrun_ticks": result.overrun_ticks,
        "safety": result.safety_counts, "filter": result.filter_counts,
        "tracker": result.tracker_counts, "learning_counts": result.learning_counts,
    }


def _print_summary(summary: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"{summary['trajectory']}: per loop (x-y, paper's terms)")
    for col in ("loop", "MVDPE mm", "RMVDPE %", "MaxVDPE mm", "MVDPE 3-D mm", "model miss mm",
                "mode after"):
        t.add_column(col, justify="right")
    for r in summary["loops"]:
        mode = r["mode_after"].lower() + (" (excited)" if r.get("excited") else "")
        t.add_row(str(r["loop"]), f"{r['mvdpe_mm']:.2f}", f"{r['rmvdpe_pct']:.3f}",
                  f"{r['max_vdpe_mm']:.2f}", f"{r['mvdpe_3d_mm']:.2f}",
                  f"{r.get('model_mvdpe_mm', r['mvdpe_mm']):.2f}", mode)
    c = Console()
    c.print(t)
    if any(r.get("excited") for r in summary["loops"]):
        c.print("excited: the setpoints were moved off the path to collect pairs on it (the "
                "model's miss, tip against the setpoints given, is the model miss column); "
                "such a loop does not end learning")
    if summary["loops"]:
        c.print(f"first loop RMVDPE {summary['first_loop_rmvdpe_pct']:.3f} %, last "
                f"{summary['last_loop_rmvdpe_pct']:.3f} %, reduction "
                f"{summary['rmvdpe_reduction_pct']:.1f} %; weights versions adopted: "
                f"{len(summary['weights_versions'])}")
    c.print(f"stopped: {summary['stop']['text']}; overruns {summary['overruns']}")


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
        "tdcr run", description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="exit status:\n" + "\n".join(f"  {k}  {v}" for k, v in EXIT_CODES.items()))
    p.add_argument("--rig", help="rig file (default: the shipped example rig)")
    p.add_argument("--bundle", type=Path, help="calibration bundle from tdcr calibrate (its "
                   "folder, or the --out folder whose 'current' bundle is used)")
    p.add_argument("--calibration", type=Path, help="calibration.json (e.g. in a bundle)")
    p.add_argument("--calibrate", action="store_true",
                   help="calibrate now (pre-flight, zeroing, registration) before the run")
    p.add_argument("--trajectory", default="circle")
    p.add_argument("--trajectory-size", action="append", default=[], metavar="KEY=MM",
                   help="a size of the trajectory in mm (repeatable): circle diameter_mm, "
                        "rectangle width_mm and height_mm, triangle side_mm, figure-eight "
                        "width_mm and height_mm; default: the paper's sizes")
    p.add_argument("--loops", type=int, default=10)
    p.add_argument("--loop-period-s", type=float, help="time per loop (default 20 s)")
    p.add_argument("--weights", type=Path, help="initial weights (safetensors); default: the "
                   "paper's de novo start (one epoch on 100 CC samples)")
    p.add_argument("--model", default="ccminn", choices=("ccminn", "fnn"),
                   help="the de novo model when no --weights are given (fnn: the paper's "
                        "baseline)")
    p.add_argument("--no-learning", action="store_true", help="application mode only")
    p.add_argument("--bus", help="bus URL, overriding the rig file (e.g. from tdcr sim)")
    p.add_argument("--tracker-port", help="tracker serial port, overriding the rig file")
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
        return EXIT_BAD_INPUT

    try:
        size = parse_trajectory_size(args.trajectory_size)
    except ValueError as exc:
        print(f"tdcr run: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    out = args.out or _unique(Path("runs") / run_dir_name(rig.name, args.trajectory))
    opts = RunOptions(rig=rig, out=out, trajectory=args.trajectory, trajectory_size=size,
                      loops=args.loops,
                      loop_period_s=args.loop_period_s, weights=args.weights,
                      calibration=args.calibration, bundle=args.bundle,
                      calibrate=args.calibrate,
                      learning=not args.no_learning, bus=args.bus,
                      tracker_port=args.tracker_port, lockstep=args.lockstep,
                      quiet=args.quiet, seed=args.seed,
                      stop_after_application_loops=args.stop_after_application,
                      model=args.model, closed_loop=args.closed_loop, fkm=args.fkm,
                      rig_overrides=overrides)

    try:
        summary = run(opts)
    except (BundleError, CalibrationError, WeightsError, TrajectoryError, RunInputError,
            BadBusUrl, NonLocalRemoteRefused) as exc:
        print(f"tdcr run: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    _print_summary(summary)
    print(f"run folder: {out}")
    if StopReason[summary["stop"]["reason"]] in USER_STOPS:
        return EXIT_OK
    print(f"tdcr run: safety stop: {summary['stop']['text']} (exit status {EXIT_SAFETY_STOP})",
          file=sys.stderr)
    return EXIT_SAFETY_STOP


if __name__ == "__main__":
    raise SystemExit(main())

