"""``tdcr run``: the controller a lab runs, learning online while it tracks a trajectory.

    tdcr run [--rig PATH] (--bundle DIR | --calibration FILE | --calibrate) [--trajectory circle]
             [--loops 10]
             [--weights FILE | --pretrain] [--no-learning] [--bus URL] [--tracker-port PATH]
             [--lockstep] [--out DIR] [--quiet]

Order of work: the inverse model is prepared first (loaded, or the paper's de novo start: one
epoch on 100 constant-curvature samples; scripted and warmed up) and the learner process started,
because the drives expect SYNC and the master heartbeat without pause once they are enabled;
then the drives are brought up, the tracker starts, the calibration is loaded (or made now), and
the loop thread runs. ``--bundle`` (from ``tdcr calibrate``) gives the calibration and, unless
``--weights`` is given, the initial weights; a bundle that fails its checksums or is for another
rig geometry is refused before anything starts. The main thread shows the live view and turns
SIGINT / SIGTERM into a stop: ramp to the straight pose, disable the drives, flush the run log.

Everything the run produces goes to ``--out`` (default ``runs/YYYYmmdd-HHMMSS-<rig>-<trajectory>``):
``rig.toml`` (the rig file used), ``run_log.csv``, ``summary.json``, ``calibration.json`` (when
made now), ``weights_final.safetensors``; ``tdcr runs`` lists them, ``tdcr report`` reports one.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from controller.atomic_io import atomic_write_json
from controller.rig_config import RigConfig, load_rig
from controller.safety import StopReason
from controller.trajectories import make_trajectory

__all__ = ["RunOptions", "main", "prepare_model", "run"]

log = logging.getLogger("tdcr.run")

USER_STOPS = (StopReason.RUN_COMPLETE, StopReason.SIGINT, StopReason.SIGTERM)


@dataclass
class RunOptions:
    """What ``tdcr run`` was asked to do (see the module docstring)."""

    rig: RigConfig
    out: Path
    trajectory: str = "circle"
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


def prepare_model(rig: RigConfig, weights: Path | None, seed: int = 0):
    """The live inverse model: (eager module, scripted module, numpy view of its weights, text).

    From ``weights`` (safetensors, checked against the rig), else the paper's de novo start:
    CCMINN pretrained for one epoch on 100 constant-curvature samples.
    """
    from calibration.train import pretrain_de_novo
    from controller.models import script_and_warm
    from controller.weights import model_from_file

    s, D = rig.robot.length_mm, rig.robot.tendon_radius_mm
    if weights is not None:
        model, wf = model_from_file(weights, s, D)
        source = f"weights {wf.path} ({wf.architecture})"
    else:
        model, loss = pretrain_de_novo(rig, seed)
        source = f"CCMINN pretrained on 100 CC samples (one epoch, MAPE {loss:.3f} %)"
    example = torch.tensor([[30.0, -20.0]], dtype=torch.float32)
    scripted = script_and_warm(model, example)
    return model, scripted, model.flat.detach().numpy(), source


def run(opts: RunOptions) -> dict[str, Any]:
    """Run the controller; returns the summary (also written to ``out/summary.json``)."""
    from calibration.calibrate import zero_and_register
    from calibration.preflight import run_preflight
    from calibration.result import CalibrationResult
    from calibration.rig_io import RigIO
    from controller.learner import LearnerHandle, LearnerOptions
    from controller.loop import ControlLoop
    from controller.online_training import TrainerSpec
    from controller.run_log import RunLog
    from controller.tip_filter import Registration
    from controller.weights import save_weights
    from firmware_bridge.epos4 import Epos4Drives
    from firmware_bridge.ndi.client import connect_from_rig
    from firmware_bridge.transport import open_bus_from_rig, open_bus_from_url

    rig = opts.rig
    out = opts.out
    out.mkdir(parents=True, exist_ok=True)
    started_at = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    if rig.source and Path(rig.source).is_file():  # the configuration this run used
        from controller.atomic_io import atomic_write_bytes

        atomic_write_bytes(out / "rig.toml", Path(rig.source).read_bytes())
    given = [n for n, v in (("--bundle", opts.bundle), ("--calibration", opts.calibration),
                            ("--calibrate", opts.calibrate)) if v]
    if len(given) != 1:
        raise ValueError("give one of --bundle DIR or --calibration FILE (from tdcr calibrate) "
                         f"or --calibrate, not {' and '.join(given) or 'none'}")
    calib = CalibrationResult.load(opts.calibration, rig) if opts.calibration else None
    weights_path = opts.weights
    if opts.bundle is not None:
        from calibration.bundle import load_bundle

        bundle = load_bundle(opts.bundle, rig)
        calib = bundle.calibration
        if weights_path is None:
            weights_path = bundle.weights_path
        log.info("bundle %s", bundle.path)
    size = {}
    if opts.loop_period_s is not None:
        size["loop_period_s"] = opts.loop_period_s
    traj = make_trajectory(opts.trajectory, **size)

    model, scripted, weights, source = prepare_model(rig, weights_path, opts.seed)
    log.info("model: %s", source)
    learner = None
    if opts.learning:
        spec = TrainerSpec.from_rig(rig, model_name=type(model).__name__.lower())
        learner = LearnerHandle(spec, weights.copy(),
                                LearnerOptions(pool_capacity=rig.learning.pool_capacity))
        learner.start(wait=True)
    bus = open_bus_from_url(opts.bus, rig.bus.bitrate) if opts.bus else open_bus_from_rig(rig.bus)
    client = None
    drives = None
    try:
        drives = Epos4Drives(bus, rig)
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
        run_log = RunLog(out / "run_log.csv")
        loop = ControlLoop(rig, drives, client, scripted, weights, calib.zero_mm,
                           Registration.from_calibration(calib.registration), traj, opts.loops,
                           learner=learner, learning=opts.learning, lockstep=opts.lockstep,
                           run_log=run_log)
        result = _run_loop_thread(loop, opts)
    finally:
        if client is not None:
            client.close()
        if drives is not None and not drives.safe_state:
            try:
                drives.shutdown()
            except Exception as exc:  # already shut down by the loop, or the bus is gone
                log.debug("shutdown: %s", exc)
        bus.shutdown()
        if learner is not None:
            learner.close()
    save_weights(out / "weights_final.safetensors", model,
                 extra={"source": source, "versions": str(len(result.weights_versions))})
    summary = _summary(opts, traj, result, source)
    summary["started_at"] = started_at
    summary["length_mm"] = rig.robot.length_mm
    atomic_write_json(out / "summary.json", summary)
    return summary


def _run_loop_thread(loop, opts: RunOptions):
    """The loop in its own thread; the main thread watches signals and shows the view."""
    from controller.loop_timing import GcPause, realtime_setup

    box: dict[str, Any] = {}

    def body() -> None:
        if not opts.lockstep:
            lc = opts.rig.loop
            realtime_setup(cpu=None if lc.cpu < 0 else lc.cpu, priority=lc.rt_priority)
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


def _summary(opts: RunOptions, traj, result, source: str) -> dict[str, Any]:
    loops = [{"loop": r.index + 1, "mvdpe_mm": r.metrics.mvdpe_mm,
              "rmvdpe_pct": r.metrics.rmvdpe_pct, "max_vdpe_mm": r.metrics.max_vdpe_mm,
              "mvdpe_3d_mm": r.metrics.mvdpe_3d_mm, "mode_before": r.mode_before.name,
              "mode_after": r.mode_after.name} for r in result.loops]
    first = loops[0] if loops else None
    last = loops[-1] if loops else None
    reduction = (100.0 * (1.0 - last["rmvdpe_pct"] / first["rmvdpe_pct"])
                 if first and last and first["rmvdpe_pct"] > 0 else math.nan)
    return {
        "rig": opts.rig.name, "trajectory": traj.name, "points_per_loop": traj.n_points,
        "loop_period_s": traj.loop_period_s, "model": source, "learning": opts.learning,
        "lockstep": opts.lockstep,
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
        "safety": result.safety_counts, "filter": result.filter_counts,
        "tracker": result.tracker_counts,
    }


def _print_summary(summary: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"{summary['trajectory']}: per loop (x-y, paper's terms)")
    for col in ("loop", "MVDPE mm", "RMVDPE %", "MaxVDPE mm", "MVDPE 3-D mm", "mode after"):
        t.add_column(col, justify="right")
    for r in summary["loops"]:
        t.add_row(str(r["loop"]), f"{r['mvdpe_mm']:.2f}", f"{r['rmvdpe_pct']:.3f}",
                  f"{r['max_vdpe_mm']:.2f}", f"{r['mvdpe_3d_mm']:.2f}", r["mode_after"].lower())
    c = Console()
    c.print(t)
    if summary["loops"]:
        c.print(f"first loop RMVDPE {summary['first_loop_rmvdpe_pct']:.3f} %, last "
                f"{summary['last_loop_rmvdpe_pct']:.3f} %, reduction "
                f"{summary['rmvdpe_reduction_pct']:.1f} %; weights versions adopted: "
                f"{len(summary['weights_versions'])}")
    c.print(f"stopped: {summary['stop']['text']}; overruns {summary['overruns']}")


def _unique(path: Path) -> Path:
    """``path``, or ``path-2``, ``path-3`` ... when it exists (two runs in one second)."""
    candidate, n = path, 1
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.name}-{n}")
    return candidate


def main(argv: list[str] | None = None) -> int:
    """CLI of ``tdcr run``."""
    p = argparse.ArgumentParser("tdcr run", description=__doc__.splitlines()[0])
    p.add_argument("--rig", help="rig file (default: the shipped example rig)")
    p.add_argument("--bundle", type=Path, help="calibration bundle from tdcr calibrate (its "
                   "folder, or the --out folder whose 'current' bundle is used)")
    p.add_argument("--calibration", type=Path, help="calibration.json (e.g. in a bundle)")
    p.add_argument("--calibrate", action="store_true",
                   help="calibrate now (pre-flight, zeroing, registration) before the run")
    p.add_argument("--trajectory", default="circle")
    p.add_argument("--loops", type=int, default=10)
    p.add_argument("--loop-period-s", type=float, help="time per loop (default 20 s)")
    p.add_argument("--weights", type=Path, help="initial weights (safetensors); default: the "
                   "paper's de novo start (one epoch on 100 CC samples)")
    p.add_argument("--no-learning", action="store_true", help="application mode only")
    p.add_argument("--bus", help="bus URL, overriding the rig file (e.g. from tdcr sim)")
    p.add_argument("--tracker-port", help="tracker serial port, overriding the rig file")
    p.add_argument("--lockstep", action="store_true",
                   help="the bus is a tdcr sim --lockstep: each SYNC is one cycle")
    p.add_argument("--out", type=Path, help="output folder (default runs/<time>)")
    p.add_argument("--quiet", action="store_true", help="no live view")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    rig = load_rig(args.rig)
    from controller.records import run_dir_name

    out = args.out or _unique(Path("runs") / run_dir_name(rig.name, args.trajectory))
    opts = RunOptions(rig=rig, out=out, trajectory=args.trajectory, loops=args.loops,
                      loop_period_s=args.loop_period_s, weights=args.weights,
                      calibration=args.calibration, bundle=args.bundle,
                      calibrate=args.calibrate,
                      learning=not args.no_learning, bus=args.bus,
                      tracker_port=args.tracker_port, lockstep=args.lockstep,
                      quiet=args.quiet, seed=args.seed)
    from calibration.bundle import BundleError
    from calibration.result import CalibrationError
    from controller.weights import WeightsError

    try:
        summary = run(opts)
    except (BundleError, CalibrationError, WeightsError) as exc:
        print(f"tdcr run: {exc}", file=sys.stderr)
        return 2
    _print_summary(summary)
    print(f"run folder: {out}")
    return 0 if StopReason[summary["stop"]["reason"]] in USER_STOPS else 1


if __name__ == "__main__":
    raise SystemExit(main())

