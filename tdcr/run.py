"""``tdcr run``: the controller a lab runs, learning online while it tracks a trajectory.

    tdcr run [--rig PATH] (--bundle DIR | --calibration FILE | --calibrate)
             [--trajectory circle | circle:diameter_mm=80 | PATH.csv | PATH.json] [--loops 10]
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

The command line is ``tdcr.run_args``: it refuses a bad rig file or argument before this module
and torch are imported. Exit status (``tdcr.exit_status.EXIT_CODES``): 0 the run completed; 4
stopped by SIGINT / SIGTERM; 3 a safety stop (its reason on stderr and in summary.json); 2 bad
input (rig file, arguments, bundle, calibration, weights, bus address); 1 a crash (an unexpected
error: the robot is stopped the same way, the traceback is on stderr). Every one of them ends
through the same stop path (``run``).
"""

from __future__ import annotations

import dataclasses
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
from calibration.result import CalibrationError, CalibrationResult, rig_frame
from calibration.rig_io import RigIO, StopRequested
from calibration.train import pretrain_de_novo
from controller.learning.learner import LearnerHandle, LearnerOptions
from controller.learning.online_training import TrainerSpec
from controller.learning.supervisor import LearnerSupervisor
from controller.loop.control_loop import ControlLoop, RunResult, drive_stop
from controller.loop.feedback import FeedbackCorrector
from controller.loop.realtime import helper_priority, prepare_process
from controller.loop.safety import Stop, StopReason
from controller.loop.target_stream import TargetStream
from controller.loop.timing import GcPause, realtime_setup
from controller.loop.tip_filter import Registration
from controller.loop.tracker_link import TrackerLink
from controller.model_names import DEFAULT_INVERSE_MODEL
from controller.models import script_and_warm
from controller.models.fkm_file import load_fkm
from controller.models.weights import WeightsError, model_from_file, save_weights
from controller.path_file import is_path_file, load_path
from controller.records.atomic_io import atomic_write_bytes, atomic_write_json
from controller.records.run_log import RunLog
from controller.rig_config import RigConfig
from controller.trajectories import DEFAULT_LOOPS, Trajectory, TrajectoryError, make_trajectory
from firmware_bridge.can_log import CanLog, LoggedBus, channel_name
from firmware_bridge.epos4 import Epos4Drives
from firmware_bridge.igtl.server import IgtlError, IgtlServer, parse_igtl_address
from firmware_bridge.ndi.client import connect_from_rig
from firmware_bridge.transport import (
    BadBusUrl,
    NonLocalRemoteRefused,
    open_bus_from_rig,
    open_bus_from_url,
    parse_bus_url,
    shutdown_bus,
)
from tdcr.exit_status import stop_record

__all__ = ["INPUT_ERRORS", "RunInputError", "RunOptions", "StopRequests", "prepare_model", "run"]

log = logging.getLogger("tdcr.run")

class RunInputError(ValueError):
    """The options of a run contradict each other (the message says which)."""


#: bad input: found before anything moves, reported with exit status 2 (after the summary)
INPUT_ERRORS = (BundleError, CalibrationError, WeightsError, TrajectoryError, RunInputError,
                BadBusUrl, NonLocalRemoteRefused, IgtlError)


@dataclass
class RunOptions:
    """What ``tdcr run`` was asked to do (see the module docstring)."""

    rig: RigConfig
    out: Path
    trajectory: str | None = None  # None: the circle (or, with igtl, the streamed targets)
    #: the trajectory's sizes in mm (controller.trajectories.make_trajectory's keywords, e.g.
    #: diameter_mm); empty: its default size
    trajectory_size: dict[str, float] = field(default_factory=dict)
    #: closed paths: loops to run (None: 10); an open path runs once and refuses a count
    loops: int | None = None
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
    model: str = DEFAULT_INVERSE_MODEL
    rig_overrides: dict[str, Any] | None = None  # --set values over the rig file (recorded)
    closed_loop: bool = False  # tracker feedback through the forward model (loop.feedback)
    fkm: Path | None = None  # the forward model for closed_loop (controller.models.fkm_file)
    #: "[HOST:]PORT": serve OpenIGTLink there and take its streamed targets as the path
    #: (firmware_bridge.igtl, docs/igtl.md); None: no server
    igtl: str | None = None


def prepare_model(rig: RigConfig, weights: Path | None, seed: int = 0,
                  model_name: str = DEFAULT_INVERSE_MODEL):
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


class StopRequests:
    """SIGINT / SIGTERM from the start of a run to its end: the first signal names the stop.

    Before the loop runs, a request ends bring-up or calibration at their next tick
    (``RigIO(stop_requested=...)``, :meth:`check` between the phases); once the loop runs it is
    handed to ``ControlLoop.request_stop``. Installed from the main thread only (signals are
    delivered there); elsewhere requests come from :meth:`request` alone.
    """

    def __init__(self) -> None:
        self.stop: Stop | None = None
        self._loop: ControlLoop | None = None
        self._lock = threading.Lock()
        self._old: dict[int, Any] = {}

    def install(self) -> None:
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT,
                                                                        signal.SIGTERM)}

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}

    def _on_signal(self, signum: int, _frame: Any) -> None:
        reason = StopReason.SIGINT if signum == signal.SIGINT else StopReason.SIGTERM
        self.request(reason, f"signal {signal.Signals(signum).name}")

    def request(self, reason: StopReason, detail: str = "") -> None:
        with self._lock:
            if self.stop is None:
                self.stop = Stop.of(reason, detail)
            loop = self._loop
        if loop is not None:
            loop.request_stop(reason, detail)

    def attach(self, loop: ControlLoop) -> None:
        """From now on requests go to ``loop`` (one made before is handed over now)."""
        with self._lock:
            self._loop = loop
            stop = self.stop
        if stop is not None:
            loop.request_stop(stop.reason, stop.detail)

    def why(self) -> str:
        """The stop requested so far ("" when none): RigIO's ``stop_requested``."""
        return str(self.stop) if self.stop is not None else ""

    def check(self) -> None:
        """Raise StopRequested when a stop was requested (between the phases of a run)."""
        if self.stop is not None:
            raise StopRequested(str(self.stop))


def run(opts: RunOptions) -> dict[str, Any]:
    """Run the controller; returns the summary (also written to ``out/summary.json``).

    Every way the run ends goes through one path: the loop's own stop (ramp or quick stop,
    disable) when it ran; else the drives quick-stopped and disabled as soon as a signal or an
    error ends bring-up or calibration; then the tracker, the bus, the CAN log and the learner
    closed, and ``summary.json`` written with the stop's reason (an exception's type and text
    included). Bad input found before anything moved is raised after the summary."""
    requests = StopRequests()
    requests.install()
    try:
        return _run(opts, requests)
    finally:
        requests.restore()


def _run(opts: RunOptions, requests: StopRequests) -> dict[str, Any]:
    rig = opts.rig
    out = opts.out
    out.mkdir(parents=True, exist_ok=True)
    started_at = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    phase = "set-up"
    result: RunResult | None = None
    stop: Stop | None = None
    raised: BaseException | None = None
    source = ""
    traj = None
    model = None
    run_rig, latency_note = rig, ""
    learner = client = drives = can_log = bus = supervisor = igtl = None
    learner_counts: dict[str, float] = {}
    try:
        if rig.source and Path(rig.source).is_file():  # the configuration this run used
            atomic_write_bytes(out / "rig.toml", Path(rig.source).read_bytes())
        if opts.rig_overrides:
            atomic_write_json(out / "rig_overrides.json", opts.rig_overrides)
        given = [n for n, v in (("--bundle", opts.bundle), ("--calibration", opts.calibration),
                                ("--calibrate", opts.calibrate)) if v]
        if len(given) != 1:
            raise RunInputError("give one of --bundle DIR or --calibration FILE (from tdcr "
                                "calibrate) or --calibrate, not "
                                f"{' and '.join(given) or 'none'}")
        calib = CalibrationResult.load(opts.calibration, rig) if opts.calibration else None
        weights_path = opts.weights
        if opts.bundle is not None:
            bundle = load_bundle(opts.bundle, rig)
            calib = bundle.calibration
            if weights_path is None:
                weights_path = bundle.weights_path
            log.info("bundle %s", bundle.path)
        if calib is not None:  # its registration maps the frame this rig measures the tip in
            calib.check_frame(rig, f"the calibration of bundle {opts.bundle}" if opts.bundle
                              else f"the calibration {opts.calibration}")
        if opts.igtl is not None:  # started below, before any motion
            igtl = _igtl_server(opts)
            traj = TargetStream.from_rig(rig, igtl)
        else:
            traj = _trajectory(opts)
        corrector = _prepare_corrector(opts)
        model, scripted, weights, source = prepare_model(rig, weights_path, opts.seed,
                                                         opts.model)
        log.info("model: %s", source)
        requests.check()
        if opts.learning:
            phase = "learner start"
            spec = TrainerSpec.from_rig(
                rig, model_name=model.model_name,
                # a closed path's pool is its whole loop: trained alone (learning.replay_pools)
                replay_pools=0 if traj.closed else rig.learning.replay_pools,
                path_xy=tuple((float(x), float(y)) for x, y in getattr(traj, "points", ())),
                zero_mm=tuple(calib.zero_mm) if calib is not None else (0.0,) * 4)
            learner = LearnerHandle(spec, weights.copy(),
                                    LearnerOptions(pool_capacity=rig.learning.pool_capacity))
            learner.start(wait=True)
            supervisor = LearnerSupervisor(learner, hung_s=rig.learning.learner_hung_s,
                                           max_restarts=rig.learning.max_learner_restarts)
            supervisor.start()
        memory_locked = False
        if not opts.lockstep:  # threads started from here on inherit it (the loop raises its own)
            helper_priority()
            memory_locked = prepare_process()  # the slow, process-wide part, before bring-up
        if igtl is not None:  # its thread at the helpers' priority (a SCHED_OTHER thread was
            _start_igtl(igtl)  # starved for 1 s by the FIFO ones on a loaded VM); a port in
        requests.check()  # use is refused here, before any motion
        phase = "bring-up"
        bus = open_bus_from_url(opts.bus, rig.bus.bitrate) if opts.bus \
            else open_bus_from_rig(rig.bus)
        can_log = _open_can_log(out, opts)
        bus = LoggedBus(bus, can_log)  # every frame of the drives' bus into can.log
        drives = Epos4Drives(bus, rig, lockstep=opts.lockstep)
        drives.bring_up()
        requests.check()
        phase = "tracker start"
        client, tools = connect_from_rig(rig, port=opts.tracker_port)
        requests.check()
        if calib is None:
            phase = "calibration"
            io = RigIO(drives, client, rig, lockstep=opts.lockstep, tools=tools,
                       stop_requested=requests.why)
            run_preflight(io).raise_if_failed()
            zero, reg = zero_and_register(io, rig)
            calib = CalibrationResult.of(rig, zero, reg)
            calib.save(out / "calibration.json")
            log.info("calibrated: registration residual %.3f mm", reg.residual_rms_mm)
            if learner is not None:
                learner.set_zero_mm(calib.zero_mm)
        requests.check()
        phase = "loop"
        run_rig, latency_note = with_measured_latency(rig, calib.registration)
        log.info("%s", latency_note)
        run_log = RunLog(out / "run_log.csv")
        loop = ControlLoop(run_rig, drives, client, scripted, weights, calib.zero_mm,
                           Registration.from_calibration(calib.registration), traj,
                           opts.loops or DEFAULT_LOOPS,
                           learner=learner, learning=opts.learning, lockstep=opts.lockstep,
                           run_log=run_log,
                           stop_after_application_loops=opts.stop_after_application_loops,
                           corrector=corrector, tools=tools, supervisor=supervisor,
                           tracker_link=TrackerLink(
                               lambda: connect_from_rig(rig, port=opts.tracker_port)),
                           publisher=igtl)
        requests.attach(loop)
        try:
            result = _run_loop_thread(loop, opts, memory_locked)
        finally:  # a line that failed and was re-opened: the loop's client is the new one
            loop.link.close()
            client = loop.tracker
    except StopRequested:
        stop = requests.stop
        log.warning("stopped during %s: %s", phase, stop)
    except Exception as exc:
        raised = exc
        if drives is not None and drives.safe_state and not isinstance(exc, INPUT_ERRORS):
            # a drive fault or a lost link that ended bring-up or calibration: a safety stop
            stop = drive_stop(drives)
            log.error("%s during %s: %s", type(exc).__name__, phase, exc)
        elif isinstance(exc, INPUT_ERRORS):
            stop = Stop.of(StopReason.BAD_INPUT, f"{type(exc).__name__} during {phase}: {exc}")
        else:
            stop = Stop.crash(exc, f"during {phase}")
            log.exception("%s during %s", type(exc).__name__, phase)
    finally:
        if supervisor is not None:
            supervisor.stop()
        learner_counts = _learner_counts(learner)
        _close_all(client, drives, bus, can_log, learner, igtl)
    loop_ran = result is not None
    if result is None:  # the loop did not run: the drives were quick-stopped above
        assert stop is not None
        result = RunResult(stop=stop)
    if model is not None and loop_ran:
        save_weights(out / "weights_final.safetensors", model,
                     extra={"source": source, "versions": str(len(result.weights_versions))})
    summary = _summary(opts, traj, result, source)
    summary["started_at"] = started_at
    summary["phase"] = phase
    summary["length_mm"] = rig.robot.length_mm
    summary["tracker_latency_s"] = run_rig.tracker.latency_s
    summary["tracker_latency"] = latency_note
    # what the tip was measured in: the tracker frame, or the reference tool's on the base
    summary["tracker_frame"] = rig_frame(rig)
    summary["can_log"] = can_log.stats() if can_log is not None else None
    summary["learner"] = ({**supervisor.summary(), "counts": learner_counts}
                          if supervisor is not None else None)
    summary["igtl"] = _igtl_summary(igtl, traj)
    summary["problems"] = _problems(summary)
    atomic_write_json(out / "summary.json", summary)
    if isinstance(raised, INPUT_ERRORS):
        raise raised
    return summary


def _learner_counts(learner) -> dict[str, float]:
    try:
        return learner.stats() if learner is not None else {}
    except Exception as exc:  # a learner segment already gone: the summary says nothing
        log.error("the learner's counters: %s", exc)
        return {}


#: counters that mean something was lost or refused on the way: (summary section, key, what)
_PROBLEM_COUNTERS = (
    ("records", "run_log_dropped", "run-log rows dropped"),
    ("records", "drives_tx_dropped", "CAN frames the drives' driver could not send"),
    ("records", "drives_rx_bad", "CAN frames on the drives' COB-IDs that did not parse"),
    ("tracker", "crc_errors", "tracker replies with a CRC error"),
    ("tracker", "framing_errors", "tracker replies that did not parse"),
    ("tracker", "timeouts", "tracker requests unanswered"),
    ("tracker", "write_blocked", "tracker requests the line could not take"),
)


def _problems(summary: dict[str, Any]) -> list[str]:
    """What was lost or refused during the run, in words (none: an empty list)."""
    out = []
    for section, key, what in _PROBLEM_COUNTERS:
        n = (summary.get(section) or {}).get(key, 0)
        if n:
            out.append(f"{int(n)} {what}")
    can = summary.get("can_log") or {}
    if can.get("dropped"):
        out.append(f"{int(can['dropped'])} CAN frames not written to can.log")
    counts = (summary.get("learner") or {}).get("counts") or {}
    for key, what in (("rejected", "learner candidates refused"),
                      ("bad_pools", "pools the learner refused as malformed"),
                      ("errors", "pools whose update failed"),
                      ("pools_superseded", "pools superseded before the learner took them")):
        if counts.get(key):
            out.append(f"{int(counts[key])} {what}")
    return out


def _igtl_server(opts: RunOptions) -> IgtlServer:
    """The OpenIGTLink server of ``opts.igtl``, not started (IgtlError: a bad address); a
    streamed run takes no path, loop count or loop period."""
    for given, what in ((opts.trajectory, "--trajectory"), (opts.loops, "--loops"),
                        (opts.loop_period_s, "--loop-period-s"),
                        (opts.trajectory_size, "--trajectory-size")):
        if given:
            raise RunInputError(f"--igtl takes its path from the streamed targets; leave out "
                                f"{what}")
    host, port = parse_igtl_address(opts.igtl)
    return IgtlServer(host, port, publish_hz=opts.rig.igtl.publish_hz)


def _start_igtl(server: IgtlServer) -> None:
    """Start ``server`` listening (IgtlError: the port is in use, or cannot be bound)."""
    server.start()
    host, port = server.address
    log.info("OpenIGTLink: serving on %s:%d (TipToBase, TipToTracker, TargetToBase; "
             "targets as Target)", host, port)


def _igtl_summary(server, traj) -> dict[str, Any] | None:
    """The OpenIGTLink server's counters and the stream's, for summary.json."""
    if server is None:
        return None
    host, port = server.address
    doc: dict[str, Any] = {"address": f"{host}:{port}", **dataclasses.asdict(server.stats)}
    if isinstance(traj, TargetStream):
        doc.update(targets_taken=traj.received, targets_clamped=traj.clamped,
                   timeout_s=traj.timeout_s)
    return doc


def _close_all(client, drives, bus, can_log, learner, igtl=None) -> None:
    """The end of every run: tracker closed, drives quick-stopped and disabled (the loop's
    stop did it already when it ran), heartbeat stopped, bus shut down, CAN log flushed and
    closed, learner stopped, OpenIGTLink server closed. Each step is tried whatever the one
    before did."""
    steps = [
        ("tracker", lambda: client.close() if client is not None else None),
        ("drives", lambda: _disable(drives)),
        ("heartbeat", lambda: drives.stop_heartbeat() if drives is not None else None),
        ("bus", lambda: shutdown_bus(bus) if bus is not None else None),
        ("CAN log", lambda: can_log.close() if can_log is not None else None),
        ("learner", lambda: learner.close() if learner is not None else None),
        ("OpenIGTLink server", lambda: igtl.close() if igtl is not None else None),
    ]
    for name, step in steps:
        try:
            step()
        except Exception as exc:  # the summary is still written; it says what is incomplete
            log.error("closing the %s: %s: %s", name, type(exc).__name__, exc)


def _disable(drives) -> None:
    if drives is not None and drives.cyclic and not drives.safe_state:
        drives.shutdown()
        log.warning("drives quick-stopped and disabled")


def _open_can_log(out: Path, opts: RunOptions):
    """``out/can.log`` for the drives' bus, lines named by its interface (see can_log)."""

    spec = parse_bus_url(opts.bus) if opts.bus else opts.rig.bus
    return CanLog(out / "can.log", channel_name(spec.interface, spec.channel))


def _run_loop_thread(loop, opts: RunOptions, memory_locked: bool = False):
    """The loop in its own thread; the main thread shows the view (signals reach the loop
    through ``StopRequests``).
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

    thread = threading.Thread(target=body, name="control-loop")
    thread.start()
    try:
        _live_view(loop, thread, opts.quiet)
    finally:
        thread.join()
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
        if loop.traj.closed:
            t.add_row("loop", f"{st.loop_index} of {loop.loops}")
        else:
            t.add_row("segment", f"{st.loop_index} of {-(-loop.total_points // loop.segment)}"
                      f" ({loop.segment} points each)")
        t.add_row("mode", st.mode.name.lower())
        t.add_row("last loop RMVDPE", f"{st.last_rmvdpe_pct:.3f} %")
        t.add_row("weights version", str(st.weights_version))
        t.add_row("overruns", str(st.overruns))
        t.add_row("tracker", "LOST" if st.tracker_lost else "ok")
        if st.learner_restarts:
            t.add_row("learner restarts", str(st.learner_restarts))
        if st.learning_off:
            t.add_row("learning", st.learning_off)
        lost = [f"{n} {what}" for n, what in ((st.run_log_dropped, "run-log rows dropped"),
                                               (st.tx_dropped, "CAN frames not sent"),
                                               (st.rx_bad, "bad CAN frames")) if n]
        if lost:
            t.add_row("lost", ", ".join(lost))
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


def _trajectory(opts: RunOptions):
    """The run's loop: a built-in shape with its sizes, or a lab's path file
    (controller.path_file), checked against the rig."""
    name = opts.trajectory or "circle"
    if is_path_file(name):
        if opts.trajectory_size:
            raise RunInputError("--trajectory-size is for the built-in shapes, not a path file")
        traj = load_path(name, opts.rig, loop_period_s=opts.loop_period_s)
        if not traj.closed and opts.loops is not None:
            raise RunInputError(f"{name}: an open path runs once; leave out --loops")
        return traj
    size: dict[str, float] = dict(opts.trajectory_size)
    if opts.loop_period_s is not None:
        size["loop_period_s"] = opts.loop_period_s
    return make_trajectory(name, **size)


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
    path = traj if isinstance(traj, Trajectory) else None  # a stream has no points
    pool = opts.rig.learning.pool_capacity
    from_file = opts.trajectory is not None and is_path_file(opts.trajectory)
    return {
        "rig": opts.rig.name,
        "trajectory": traj.name if traj is not None else (opts.trajectory or "circle"),
        "points_per_loop": path.n_points if path is not None else None,
        # an open path is followed once and a stream has no end: judged (and learned from) a
        # pool's worth of points at a time; each entry of "loops" is then such a segment
        "trajectory_closed": traj.closed if traj is not None else None,
        "segment_points": None if traj is None else (
            path.n_points if path is not None and path.closed
            else min(path.n_points, pool) if path is not None else pool),
        "trajectory_size": dict(opts.trajectory_size),
        # a path from a file, point by point: the run folder says what was tracked
        "trajectory_file": opts.trajectory if from_file else None,
        "trajectory_points": path.points.tolist() if path is not None and from_file else None,
        "loop_period_s": path.loop_period_s if path is not None else None,
        "model": source, "learning": opts.learning, "lockstep": opts.lockstep,
        "closed_loop": opts.closed_loop, "fkm": str(opts.fkm) if opts.fkm else None,
        "feedback": result.feedback_counts,
        "stop": stop_record(result.stop),
        "loops": loops,
        "first_loop_rmvdpe_pct": first["rmvdpe_pct"] if first else None,
        "last_loop_rmvdpe_pct": last["rmvdpe_pct"] if last else None,
        "rmvdpe_reduction_pct": reduction,
        "application_mode_reached": any(r["mode_after"] == "APPLICATION" for r in loops),
        "weights_versions": [{"version": v, "t_s": t} for v, t in result.weights_versions],
        "learner_restarts": result.learner_restarts, "learning_off": result.learning_off,
        "ticks": result.ticks,
        "overruns": result.overruns, "lateness_us": result.lateness_us,
        "compute_us": result.compute_us, "overrun_ticks": result.overrun_ticks,
        "records": result.record_counts,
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
    if summary.get("learning_off"):
        c.print(f"[bold]{summary['learning_off']}[/bold]")
    if summary.get("problems"):
        c.print("lost or refused on the way: " + "; ".join(summary["problems"]))
