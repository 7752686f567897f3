"""The control loop (Duan et al. 2025, sec. 2.3, Fig. 5): one thread owns the cycle.

Per tick, in this order (docs/controller.md):

1. wait: real time, to the tick's absolute deadline (``CyclicTimer``); lockstep, until the
   drives' TPDOs of the last SYNC are in (each SYNC is one cycle of simulated time);
2. read the drives (TPDO, EMCY, heartbeat; non-blocking);
3. read the tracker (the pipelined reply, if one has arrived; a new request when none is out);
4. Kalman filter: fuse the frame (timed by its frame number), predict to now;
5. trajectory setpoint; at each trajectory point: the quality monitor, and in learning mode the
   data cache pool (full pool -> the learner); at the end of a loop: the mode decision;
6. inverse model (TorchScript CCMINN) -> cable lengths (+ in closed-loop mode the tracker
   feedback's correction, ``controller.loop.feedback``) -> module positions;
7. safety filter -> RPDO + SYNC;
8. the tick's record to the run log's ring (written by its own thread).

New weights from the learner are adopted between two ticks (one copy into the live model's flat
buffer). Nothing in the tick blocks, pickles or allocates numpy arrays; the one exception is the
monitor's end of a loop (once per 100 points).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch

from controller.learning.cache_pool import CachePool
from controller.learning.excitation import Excitation
from controller.learning.monitor import LoopRecord, QualityMonitor
from controller.loop.clock import LockstepClock, RealClock
from controller.loop.safety import (
    STOP_ACTIONS,
    SafetyFilter,
    Stop,
    StopAction,
    StopReason,
    StraightRamp,
    Verdict,
)
from controller.loop.target_stream import TargetStream
from controller.loop.timing import CyclicTimer, GcPause
from controller.loop.tip_filter import FuseResult, Registration, TipFilter, quat_to_matrix
from controller.loop.tool_pose import ToolFrames, ToolRead
from controller.loop.tracker_link import TrackerLink
from controller.modes import Mode
from controller.records.run_log import RunLog, TickRecord
from controller.rig_config import RigConfig
from controller.trajectories import Trajectory
from firmware_bridge.epos4 import SafeCause
from firmware_bridge.ndi.tools import ToolHandles

if TYPE_CHECKING:  # the corrector pulls in the forward models; the loop only calls it
    from collections.abc import Callable

    from controller.loop.feedback import FeedbackCorrector

__all__ = ["ControlLoop", "LoopStatus", "RunResult", "positions_from_lengths"]

log = logging.getLogger(__name__)

LOCKSTEP_TPDO_TIMEOUT_S = 2.0  # a lockstep simulator that does not answer a SYNC is lost
LEARNER_CHECK_EVERY_S = 0.5  # how often the loop looks at the learner's health
#: lockstep: an update's weights are adopted this much simulated time after its pool was
#: handed over, never earlier or later, so that a run does not depend on how fast the machine
#: trains (an update, FTRL and the L-BFGS refinement, takes ~110-160 ms median, 180 ms p90 on
#: this machine kind: benchmarks.learner's learner_update_ms)
LOCKSTEP_LEARNER_S = 0.2
#: a point is due this much before its trajectory time (s): lockstep's clock adds cycles in
#: floating point, so the tick of a point's time may read a hair before it
POINT_DUE_SLACK_S = 1e-6
LOCKSTEP_LEARNER_WAIT_S = 20.0  # lockstep: longest wall wait for an update to finish
PREROLL_S = 2.0  # longest hold at the start waiting for the first tracker frame (loop time)
APPROACH_MAX_S = 5.0  # longest move to the first trajectory point before the clock starts
APPROACH_SETTLE_S = 0.5  # time held at the first point before the trajectory starts
APPROACH_TOLERANCE_MM = 0.01  # the setpoint has arrived when within this of the command
#: learning.hold_for_update: longest hold of a loop's start for an update (then the loop goes on
#: with the weights it has; a learner that died or refused is not waited for beyond this)
HOLD_MAX_S = 5.0


@dataclass
class LoopStatus:
    """What the supervising thread shows; written by the loop thread, read without a lock."""

    tick: int = 0
    t_s: float = 0.0
    loop_index: int = 0
    mode: Mode = Mode.LEARNING
    weights_version: int = 0
    last_rmvdpe_pct: float = math.nan
    overruns: int = 0
    lateness_p99_us: float = math.nan
    learner_restarts: int = 0
    learning_off: str = ""  # why learning was switched off mid-run ("" while it is on)
    run_log_dropped: int = 0  # rows the run log could not take (a stop)
    tx_dropped: int = 0  # CAN frames the drives' driver could not send
    rx_bad: int = 0  # CAN frames on the drives' COB-IDs that did not parse
    tracker_lost: bool = False
    stopping: str = ""


@dataclass
class RunResult:
    """How a run ended."""

    stop: Stop
    loops: list[LoopRecord] = field(default_factory=list)
    ticks: int = 0
    overruns: int = 0
    lateness_us: dict[str, float] = field(default_factory=dict)
    compute_us: dict[str, float] = field(default_factory=dict)
    overrun_ticks: list[dict[str, float]] = field(default_factory=list)
    weights_versions: list[tuple[int, float]] = field(default_factory=list)
    learner_restarts: int = 0
    learning_off: str = ""  # why learning was switched off mid-run ("" if it was not)
    #: what was lost on the way: run-log rows dropped, CAN frames not sent or not parsed
    record_counts: dict[str, int] = field(default_factory=dict)
    safety_counts: dict[str, int] = field(default_factory=dict)
    filter_counts: dict[str, int] = field(default_factory=dict)
    tracker_counts: dict[str, int] = field(default_factory=dict)
    feedback_counts: dict[str, int] = field(default_factory=dict)  # closed-loop mode only
    #: loop starts held for an update, the time held (s), trajectory points measured excited
    learning_counts: dict[str, float] = field(default_factory=dict)


class ControlLoop:
    """The cycle. ``run()`` in the loop thread; ``request_stop(reason)`` from any thread.

    ``drives``: :class:`firmware_bridge.epos4.Epos4Drives`, enabled. ``tracker``:
    :class:`firmware_bridge.ndi.client.NdiClient`, tracking. ``model``: the scripted inverse
    model, tip (1, 2) mm -> cable lengths (1, 4) mm, whose parameters view ``weights`` (its
    float32 flat buffer as numpy). ``zero_mm``: module positions of the straight pose;
    ``registration``: the frame the tip is measured in (the tracker's, or the reference
    tool's when ``tools`` has one) -> base. ``tools``: the tools' port handles (the tip's and
    the reference's; None: the first tool of each reply, no reference). ``learner``: a started
    ``LearnerHandle`` or None. ``corrector``: closed-loop mode, a :class:`FeedbackCorrector`
    (None: pure feed-forward).
    """

    def __init__(self, rig: RigConfig, drives, tracker, model: torch.jit.ScriptModule,
                 weights: np.ndarray, zero_mm: np.ndarray, registration: Registration,
                 trajectory: Trajectory, loops: int, *, learner=None, learning: bool = True,
                 lockstep: bool = False, run_log: RunLog | None = None,
                 stop_after_application_loops: int = 0,
                 corrector: FeedbackCorrector | None = None,
                 tools: ToolHandles | None = None, supervisor=None,
                 tracker_link: TrackerLink | None = None, publisher=None) -> None:
        if loops < 1:
            raise ValueError(f"loops = {loops}: must be >= 1")
        if stop_after_application_loops < 0:
            raise ValueError(f"stop_after_application_loops = {stop_after_application_loops}: "
                             "must be >= 0 (0: run all loops)")
        self.rig = rig
        self.drives = drives
        self.tracker = tracker
        # the tools' port handles (from loading their ROMs): the frames of those tools,
        # whatever else is in view, the tip relative to the reference tool when there is one;
        # None takes the first tool of each reply (one tool in view)
        self.tools = ToolFrames(tools)
        # a confirmed jump of the measured tip beyond this: its frame moved (safety)
        self._jump_stop_mm = float(rig.safety.frame_jump_stop_mm)
        # a tracker line that fails is re-opened by the link, off the cycle thread
        self.link = tracker_link if tracker_link is not None else TrackerLink(None)
        self._tracker_up = True
        self._lost_stop_s = float(rig.safety.tracker_lost_stop_s)
        self._tracker_bad_said = 0  # damaged tracker replies already reported
        self._tracker_counts_before: dict[str, int] = {}  # of clients whose line failed
        self.model = model
        self.weights = weights
        self.zero_mm = np.asarray(zero_mm, dtype=float).copy()
        self.registration = registration
        self.traj = trajectory
        # targets streamed by another program (tdcr run --igtl): the trajectory is the stream
        self.stream = trajectory if isinstance(trajectory, TargetStream) else None
        # where the tip, the target and the mode are served to other programs (an IgtlServer:
        # publish() copies a few numbers, its own thread sends them); None: nowhere
        self.publisher = publisher
        self._p_T = np.full(3, math.nan)  # the newest frame's marker in the tracker frame
        self._R_T = np.eye(3)  # and its orientation (rotation tracker <- marker)
        # the target published: this tick's desired x, y, and z as given (a stream's target)
        # or the path's point's constant-curvature z
        self._target3 = np.zeros(3)
        self.loops = int(loops)
        self.learner = learner
        # the learner's supervisor (controller.learning.supervisor, its own thread): restarts
        # a dead or hung learner; the loop only reads whether learning was switched off
        self.supervisor = supervisor
        self._learning_off = ""
        self._learner_goal = 0  # lockstep: the learner's finished count the next update makes
        self._submitted_goal = 0  # the learner's finished count once it has the last pool
        self._learner_due_s = 0.0  # lockstep: when (simulated s) its weights are adopted
        self.learning = bool(learning and learner is not None)
        self.lockstep = lockstep
        self.run_log = run_log
        self.corrector = corrector  # closed-loop mode: tracker feedback on the feed-forward
        if corrector is not None and trajectory.closed:  # it learns the error that repeats
            corrector.repeat_every(trajectory.loop_period_s)  # every loop
        self._traj_t_s = math.nan  # trajectory time of this tick (s; NaN before it starts)
        self._last_log_t = 0.0  # run time of the last run-log row (s)
        # the paper's protocol: learn until the threshold, then this many open-loop loops
        self.stop_after_application_loops = int(stop_after_application_loops)
        self._application_loops = 0
        self.s = rig.robot.length_mm
        self.rate_hz = rig.loop.rate_hz
        self.cycle_s = 1.0 / self.rate_hz
        self.clock = LockstepClock() if lockstep else RealClock(spin_s=rig.loop.spin_us * 1e-6)
        # preallocated tick buffers
        self._xy = np.empty(2)
        self._path_xy = np.empty(2)  # the desired point before the excitation
        self._excited = False  # this tick's desired point carries the excitation
        self._loop_excited = False  # a point of this loop was measured excited (it will not
        # end learning)
        self._infer = _one_tip_call(model)
        self._last_x = self._last_y = 0.0  # the model's last input (mm), for the pre-warm
        self.timer = CyclicTimer(self.rate_hz, self.clock, spin_s=rig.loop.spin_us * 1e-6,
                                 skip_policy=rig.loop.skip_policy, prewarm=self._prewarm,
                                 prewarm_s=rig.loop.prewarm_us * 1e-6)
        self.filter = TipFilter.from_rig(rig)
        self.safety = SafetyFilter(rig, zero_mm=self.zero_mm,
                                   initial_mm=np.asarray(drives.position_mm, dtype=float))
        n = trajectory.n_points
        # the monitor judges a segment of points: a closed path's loop, an open path's pool's
        # worth (its last segment may be shorter)
        self.segment = n if trajectory.closed else min(n, rig.learning.pool_capacity)
        self.monitor = QualityMonitor.from_rig(rig, self.segment,
                                               learning_enabled=self.learning)
        self.pool = CachePool.from_rig(rig, self.zero_mm)
        self._pair_commands = rig.learning.pair_lengths == "command"
        self.excitation = Excitation.from_rig(rig, trajectory)
        # a stream cannot wait for an update: its sender keeps the time
        self._hold = rig.learning.hold_for_update and self.learning and self.stream is None
        self._hold_settle_ticks = round(rig.learning.hold_settle_s * self.rate_hz)
        self._hold_limit_ticks = round(HOLD_MAX_S * self.rate_hz)
        self._held_ticks = 0  # ticks the trajectory clock stood still (learning holds)
        self._holds = 0  # loop starts held for an update
        self._hold_start = 0  # tick the current hold began
        self._settle = -1  # in a hold: ticks left to hold once the weights are in; -1: none
        self.total_points = self.loops * n if trajectory.closed else n
        self.desired_z = _desired_z(trajectory, self.s) if self.stream is None else None
        self.status = LoopStatus(mode=Mode.LEARNING if self.learning else Mode.APPLICATION)
        self.mode = self.status.mode
        self.result: RunResult | None = None
        self._stop: Stop | None = None
        self._stop_lock = threading.Lock()
        self._cmd = np.empty(4)
        self._zero_plus_s = self.zero_mm + self.s
        self._zs = tuple(float(v) for v in self._zero_plus_s)
        self._lengths_now = np.empty(4)
        self._p_B = np.full(3, math.nan)  # the newest frame's tip in B (NaN: tool missing)
        self._rec = TickRecord()
        self._versions: list[tuple[int, float]] = []
        self._tracker_lost_since: float | None = None
        self._preroll_ticks = 0
        self.gc: GcPause | None = None  # set by the runner around run()
        torch.set_num_threads(1)

    # ------------------------------------------------------------------ control

    def request_stop(self, reason: StopReason, detail: str = "") -> None:
        """Ask the loop to stop (thread-safe); the first reason wins."""
        with self._stop_lock:
            if self._stop is None:
                self._stop = Stop.of(reason, detail)

    def run(self) -> RunResult:
        """Run the trajectory for the configured loops, then ramp to straight and stop."""
        # the loop never needs autograd; inference mode also skips the version counters and
        # view tracking (measured 182 against 203 us per model call after a sleep)
        with torch.inference_mode():
            return self._run()

    def _run(self) -> RunResult:
        """The cycle, and the one way out of it: whatever ends it (the run's end, a safety
        stop, a requested stop or any exception raised in it) goes through ``_finish``."""
        k = 0
        try:
            stop, k = self._cycle()
        except Exception as exc:  # the cycle's own stops did not catch it: stop safely, say why
            log.exception("exception in the cycle")
            stop = Stop.crash(exc, "in the cycle")
            k = self.status.tick
            if self.timer.in_tick:  # it broke off mid-tick: close that tick, then ramp
                self._done()
        self.status.stopping = str(stop)
        log.warning("stopping: %s", stop)
        self._finish(stop, k)
        assert self.result is not None
        return self.result

    def _cycle(self) -> tuple[Stop, int]:
        """Pre-roll, approach, then the trajectory's ticks until a stop; (the stop, ticks)."""
        points = 0
        last_learner_check = 0.0
        self.timer.start()
        stop = self._preroll()
        if stop is None:
            stop = self._approach()
        # the trajectory's clock starts with the first tick after the pre-roll
        k = self._preroll_ticks
        t_start = self.clock.now_s() + (self.cycle_s if self.lockstep else 0.0)
        next_point_t = 0.0
        while stop is None:
            lateness = self._wait(k)
            now = self.clock.now_s()
            stop = self._read_inputs(now)
            if stop is not None:
                self._done()
                break
            t_tick = now - t_start
            t = t_tick - self._held_ticks * self.cycle_s
            if self.stream is not None:
                stop = self._poll_stream()
                if stop is not None:
                    self._done()
                    break
            # a point is due by the trajectory's clock, not by counting ticks: in real time a
            # late tick is not caught up, and counted ticks fall behind the clock the setpoints
            # follow, so the tip would be measured further along the path than its point
            due = t >= next_point_t - POINT_DUE_SLACK_S
            if due and self.stream is not None and not self.stream.fresh():
                due = False  # the sender paused: a parked robot is not a path to learn from
                next_point_t = t + self.traj.sample_period_s
            if due and self._holding(k, points):
                due = False
                self._held_ticks += 1  # the trajectory clock stands still this tick
                t -= self.cycle_s
            # trajectory point boundary: monitor, pool, mode
            if due:
                self._settle = -1
                if points >= self.total_points:
                    stop = Stop.of(StopReason.RUN_COMPLETE, f"{self.loops} loops done"
                                   if self.traj.closed else "the path is done")
                    self._done()
                    break
                # point ``points`` is due now: the setpoint is on it, measure the tip there
                self._point_done(points, now)
                points += 1
                next_point_t = (points * self.traj.sample_period_s if self.stream is None
                                else t + self.traj.sample_period_s)
            self.traj.position_at(t, out=self._xy)
            self._excited = self.mode is Mode.LEARNING and self.excitation.amplitude_mm > 0.0
            if self._excited:
                np.copyto(self._path_xy, self._xy)
                self.excitation.apply(t, self._xy)
            self._traj_t_s = t
            self._command(now)
            self._send(now)
            if self.publisher is not None:
                self._publish(now)
            self._log(t_tick, lateness, t)
            self._adopt_weights(t)
            if now - last_learner_check > LEARNER_CHECK_EVERY_S:
                last_learner_check = now
                if self.learner is not None:
                    self._check_learner()
                self._check_counters()
            with self._stop_lock:
                if self._stop is not None:
                    stop = self._stop
            if stop is None and self.safety.stop_requested:
                stop = self.safety.stop_request
            self._done()
            k += 1
            self.status.tick = k
            self.status.t_s = t
            self.status.overruns = self.timer.overruns
        return stop, k

    def _preroll(self) -> Stop | None:
        """Hold the pose, ticking, until the tip filter has its first frame (at most
        ``PREROLL_S`` of loop time): the trajectory clock starts on a tracked robot."""
        limit = round(PREROLL_S * self.rate_hz)
        k = 0
        while k < limit:
            self._wait(k)
            now = self.clock.now_s()
            stop = self._read_inputs(now, quiet=True)
            if stop is None:
                self._send(now)
            self._done()
            k += 1
            if stop is not None:
                self._preroll_ticks = k
                return stop
            if not self.filter.lost:
                break
        self._preroll_ticks = k
        self._tracker_lost_since = None
        if self.filter.lost:
            return Stop.of(StopReason.TRACKER_LOST,
                           f"no tracker frame within {PREROLL_S:g} s of the start")
        return None

    def _approach(self) -> Stop | None:
        """Move to the trajectory's first point (the model's command for it, through the
        safety filter's rate limit) and settle there before the trajectory clock starts, so
        the first loop measures tracking rather than the way from the straight pose. At most
        ``APPROACH_MAX_S``; nothing is measured or learned on the way."""
        stop = self._first_target() if self.stream is not None else None
        if stop is not None:
            return stop
        k = self._preroll_ticks
        limit = k + round(APPROACH_MAX_S * self.rate_hz)
        settle = round(APPROACH_SETTLE_S * self.rate_hz)
        arrived = -1
        self.traj.position_at(0.0, out=self._xy)  # a path's first point; a stream's first target
        while k < limit and stop is None:
            self._wait(k)
            now = self.clock.now_s()
            stop = self._read_inputs(now)
            if stop is None:
                self._command(now)
                self._send(now)
                if arrived < 0 and float(np.max(np.abs(self.safety.setpoint - self._cmd))) \
                        < APPROACH_TOLERANCE_MM:
                    arrived = k
            with self._stop_lock:
                stop = stop or self._stop
            self._done()
            k += 1
            if arrived >= 0 and k - arrived >= settle:
                break
        self._preroll_ticks = k
        return stop

    def _first_target(self) -> Stop | None:
        """A stream: hold the pose, ticking, until its first target (at most
        ``igtl.first_target_s``)."""
        st = self.stream
        assert st is not None
        k = self._preroll_ticks
        give_up = st.clock() + st.first_target_s  # real seconds: the sender's time
        if self.publisher is not None:
            self.publisher.set_status("WAITING", "waiting for the first target")
        log.info("waiting up to %g s for the first streamed target", st.first_target_s)
        stop = None
        while st.clock() < give_up and stop is None:
            self._wait(k)
            now = self.clock.now_s()
            stop = self._read_inputs(now)
            if stop is None:
                self._send(now)  # the setpoint held where it is
                if self.publisher is not None:
                    self._publish(now)
                if st.poll():
                    break
            with self._stop_lock:
                stop = stop or self._stop
            self._done()
            k += 1
        else:
            if stop is None:
                stop = Stop.of(StopReason.TARGETS_STOPPED, f"no target within "
                               f"{st.first_target_s:g} s of the start")
        if stop is None:
            self._done()
            k += 1
            log.info("first target (%.1f, %.1f) mm", st.x_mm, st.y_mm)
        self._preroll_ticks = k
        return stop

    def _poll_stream(self) -> Stop | None:
        """A stream's tick: take a new target; the watchdog."""
        st = self.stream
        assert st is not None
        st.poll()
        why = st.source.stop_request
        if why is not None:
            return Stop.of(StopReason.RUN_COMPLETE, why)
        if st.timed_out():
            return Stop.of(StopReason.TARGETS_STOPPED, f"no new target for "
                           f"{st.age_s():.2f} s (igtl.timeout_s = {st.timeout_s:g})")
        return None

    def _publish(self, now: float) -> None:
        """The tip (filtered, frame B; the marker as measured, tracker frame) and the setpoint's
        desired tip to the publisher (copies; its thread sends them)."""
        t3 = self._target3
        t3[0] = self._xy[0]
        t3[1] = self._xy[1]
        if self.stream is not None:
            t3[2] = self.stream.z_mm
        self.publisher.publish(now, self.filter.position, self._p_T, t3, self._R_T)

    def _status_text(self, rec: LoopRecord) -> str:
        what = "loop" if self.traj.closed else "segment"
        return (f"{what} {rec.index + 1}: RMVDPE {rec.rmvdpe_pct:.3f} %, MVDPE "
                f"{rec.metrics.mvdpe_mm:.2f} mm, mode {rec.mode_after.name}")

    # ------------------------------------------------------------------ the tick's parts

    def _prewarm(self) -> None:
        """Before the deadline (real time): the model once on the last input, result unused,
        so that the tick's call finds its code in the caches (``loop.prewarm_us``)."""
        self._infer(self._last_x, self._last_y)

    def _wait(self, k: int) -> float:
        """Wait for tick k; returns its lateness (us)."""
        if self.lockstep and k > 0:
            self.clock.advance(self.cycle_s)
            if not self.drives.wait_for_tpdos(LOCKSTEP_TPDO_TIMEOUT_S):
                log.warning("lockstep: TPDOs of SYNC %d missing", k)
        deadline = self.timer.wait()
        return (self.clock.now_s() - deadline) * 1e6

    def _done(self) -> None:
        """End of a tick: overrun accounting, and garbage collection when there is slack."""
        slack = self.timer.done()
        if self.gc is not None:
            self.gc.gap(slack)

    def _read_inputs(self, now: float, quiet: bool = False) -> Stop | None:
        """Drives, tracker, filter. Returns a stop when a drive or the tracker demands one."""
        d = self.drives
        d.poll()
        if d.safe_state:
            return drive_stop(d)
        sample = self._poll_tracker()
        moved = None
        if sample is not None:
            tf = self.tools
            seen = tf.read(sample.reply)
            # (a reply that does not list the tool has no frame of it to date: nothing fused,
            # and the filter goes stale as when the marker is hidden; a frame whose reference
            # tool is missing is a missing frame, as one whose tip marker is)
            if seen is not ToolRead.OK:
                self._p_B.fill(math.nan)  # the run log's measured columns say it is missing
                self._p_T.fill(math.nan)
                if seen is not ToolRead.NOT_LISTED:
                    self.filter.fuse(tf.frame_number, None, now)
            else:
                self.registration.tracker_to_base(tf.position, tf.quaternion, out=self._p_B)
                jumps = self.filter.jumps
                if self.filter.fuse(tf.frame_number, self._p_B, now) is \
                        FuseResult.INITIALISED and self.filter.jumps != jumps:
                    moved = self._frame_moved()
                if self.publisher is not None:
                    h = tf.tip
                    self._p_T[:] = h.position_mm
                    q = h.quaternion
                    quat_to_matrix(q[0], q[1], q[2], q[3], self._R_T)
        self._request_frame()
        self.filter.predict(now)
        if not self._pair_commands:
            self.pool.push_positions(now, d.position_mm)
        if moved is not None:
            return moved
        lost = self.filter.lost
        if quiet:
            return None
        if lost and self._tracker_lost_since is None:
            self._tracker_lost_since = now
            log.warning("tracker lost: holding the pose, learning paused")
        elif not lost and self._tracker_lost_since is not None:
            log.warning("tracker back after %.2f s", now - self._tracker_lost_since)
            self._tracker_lost_since = None
            self.monitor.discard_loop()  # a loop with a gap says nothing about the model
        self.status.tracker_lost = lost
        if lost and now - self._tracker_lost_since > self._lost_stop_s:
            line = "" if self._tracker_up else f"; its line: {self.link.last_error}"
            return Stop.of(StopReason.TRACKER_GONE, f"no tracker frame for "
                           f"{now - self._tracker_lost_since:.1f} s{line}")
        return None

    def _frame_moved(self) -> Stop | None:
        """After a confirmed jump of the measured tip: a stop when it lands farther than the
        tip can move (``loop.max_tip_speed_mm_s`` over the time since the last accepted frame)
        by more than ``safety.frame_jump_stop_mm`` (the frame the tip is measured in moved, and
        the registration no longer holds), else None."""
        jump = self.filter.last_jump_mm
        limit = self._jump_stop_mm
        if not (limit > 0.0 and jump > limit):
            return None
        if self.tools.frame == "reference":
            what = ("the reference tool moved on the robot's base (or the tip marker on the "
                    "tip)")
            fix = "fix it and re-register the robot (tdcr calibrate)"
        else:
            what = ("the tracker frame moved (a bumped or moved camera, or the tip marker "
                    "moved on the tip)")
            fix = ("re-register the robot (tdcr calibrate); a reference tool fixed to the "
                   "base ([tracker] reference_rom) keeps the robot's frame when the camera "
                   "moves")
        log.error("the measured tip jumped %.1f mm beyond its reach: %s", jump, what)
        return Stop.of(StopReason.TRACKER_FRAME_MOVED,
                       f"the measured tip jumped {jump:.1f} mm farther than the tip can move "
                       f"(over safety.frame_jump_stop_mm = {limit:g}): {what}; the "
                       f"registration is stale: {fix}")

    def _poll_tracker(self):
        """The tracker's newest sample, or None; a failed line is handed to the link (which
        re-opens it off this thread) and its re-opened client taken up here when it is up."""
        if not self._tracker_up:
            new = self.link.take()
            if new is None:
                return None
            self.tracker, handles = new
            self.tools.tools = handles
            self._tracker_up = True
            log.warning("tracker line back: tracking again")
        try:
            return self.tracker.poll()
        except OSError as exc:
            self._tracker_line_lost(exc)
            return None

    def _request_frame(self) -> None:
        if not self._tracker_up:
            return
        try:
            self.tracker.request(self.rig.tracker.reply_mode)
            # lockstep: simulated time only moves with our SYNCs: the tracker answers this
            # request before the next SYNC goes out, so its frame is of this tick's simulated
            # time whatever the machine's speed (and a loaded machine cannot starve the filter)
            if self.lockstep and not self.tracker.wait_reply() and self.tracker.outstanding:
                log.warning("lockstep: the tracker's reply did not come before the next SYNC "
                            "(this run is not repeatable)")
        except OSError as exc:
            self._tracker_line_lost(exc)

    def _tracker_line_lost(self, exc: OSError) -> None:
        self._tracker_up = False
        self._tracker_bad_said = 0  # the next client counts from zero
        for key, value in dataclasses.asdict(self.tracker.stats).items():  # all counts
            self._tracker_counts_before[key] = self._tracker_counts_before.get(key, 0) + value
        self.link.lost(self.tracker, exc)

    def _command(self, now: float) -> None:
        """Model and safety: fills ``safety.setpoint`` for this tick."""
        x, y = float(self._xy[0]), float(self._xy[1])
        if self._tracker_lost_since is not None:
            self.safety.hold(Verdict.HELD_TRACKER_LOST)
            return
        computed = False
        if self._excited:
            # the sweep may take neither the desired point out of the workspace nor the model's
            # output beyond the travel (a hold, and 25 of them stop the run): if it would, this
            # tick follows the path
            if self.safety.check_desired(x, y):
                positions_from_lengths(self._zs, self._infer(x, y), self._cmd)
                computed = self.safety.within_travel(self._cmd)
            if not computed:
                np.copyto(self._xy, self._path_xy)
                x, y = float(self._xy[0]), float(self._xy[1])
                self.excitation.dropped_ticks += 1
        if not self.safety.check_desired(x, y):
            self.safety.hold(Verdict.HELD_DESIRED_OUTSIDE)
            return
        self._last_x = x
        self._last_y = y
        if not computed:
            positions_from_lengths(self._zs, self._infer(x, y), self._cmd)
        if self.corrector is None:
            self.safety.apply(self._cmd)
            return
        self._correct(now)
        if self.safety.apply(self._cmd) is not Verdict.OK:
            self.corrector.limited()  # anti-windup: the filter clamped or held the command

    def _correct(self, now: float) -> None:
        """Closed-loop mode: add the corrector's cable-length correction dl to the command
        (p = zero + s - (l + dl)), taken from the error of the filtered tip."""
        c = self.corrector
        if self.mode is Mode.LEARNING and not self.rig.feedback.in_learning:
            corr = c.release()
        else:
            np.subtract(self._zero_plus_s, self.drives.position_mm, out=self._lengths_now)
            corr = c.step(self._xy, self.filter.position, now - self.filter.last_accepted_s,
                          self._lengths_now, t_s=self._traj_t_s)
        np.subtract(self._cmd, corr, out=self._cmd)

    def _send(self, now: float) -> None:
        """Send this tick's setpoint (and SYNC); with ``pair_lengths = "command"`` it is also
        what the pool's pairs take their cable lengths from."""
        self.drives.tick(self.safety.setpoint)
        if self._pair_commands:
            self.pool.push_positions(now, self.safety.setpoint)

    def _holding(self, k: int, points: int) -> bool:
        """Point ``points`` (over the run) is due at tick ``k``: True while it must wait
        (``learning.hold_for_update``). A loop starts on the model its last pool made (a
        learning loop, or the first loop after the switch to application): its start point is
        held until the update is in (at most ``HOLD_MAX_S``), then ``hold_settle_s`` more."""
        if not (self._hold and points and points % self.segment == 0):
            return False
        if self._settle < 0 and self._update_pending():
            self._hold_start = k
            self._settle = self._hold_settle_ticks
            self._holds += 1
        if self._settle < 0:
            return False
        if self._update_pending() and k - self._hold_start < self._hold_limit_ticks:
            return True
        if self._settle > 0:
            self._settle -= 1
            return True
        return False

    def _update_pending(self) -> bool:
        """True while the learner works on the last pool (lockstep: until its weights' due
        time)."""
        if self.learner is None:
            return False
        if self.lockstep:
            return bool(self._learner_goal)
        return self.learner.finished() < self._submitted_goal

    def _point_done(self, index: int, now: float) -> None:
        """Trajectory point ``index`` (over the run) is due now: measure and record it (the
        tip estimate at the point's due time, when the setpoint passes through the point)."""
        j = index % self.traj.n_points
        if self.stream is None:
            px, py = float(self.traj.points[j, 0]), float(self.traj.points[j, 1])
            pz = float(self.desired_z[j])
            self._target3[2] = pz
        else:  # the target in force (z: the constant-curvature model's, at the loop's end)
            px, py, pz = self.stream.x_mm, self.stream.y_mm, math.nan
        if self._tracker_lost_since is None:
            fp = self.filter.position
            sx = sy = math.nan  # the setpoint given: the point itself unless excited
            if self._excited:  # the tick that brought the setpoint here
                self._loop_excited = True
                sx, sy = float(self._xy[0]), float(self._xy[1])
            self.monitor.add_point(px, py, fp, pz, sx, sy)
            if self.mode is Mode.LEARNING and self.excitation.enabled:
                # the model's own miss: the tip against the setpoint it was given
                self.excitation.record_miss(float(fp[0]), float(fp[1]), float(self._xy[0]),
                                            float(self._xy[1]), px, py)
        if self.mode is Mode.LEARNING and self._tracker_lost_since is None:
            self.pool.record(self.filter.fused_time_s, self.filter.fused_position, self.mode,
                             px, py)
            if self.pool.full:
                tips, lengths = self.pool.snapshot()
                self.learner.submit(tips, lengths, self.pool.sent_xy())
                self._submitted_goal = self.learner.finished() + 1
                self.pool.clear()
                if self.lockstep:
                    self._learner_due_s = now + LOCKSTEP_LEARNER_S
                    self._learner_goal = self._submitted_goal
        # the segment's last point (a closed path's loop's; an open path's pool's worth, or its
        # end): judged when every point of it was measured
        last = (index + 1) % self.segment == 0 or index + 1 == self.total_points
        if last and self.monitor.points == index % self.segment + 1:
            rec = self.monitor.end_loop(excited=self._loop_excited)
            self._loop_excited = False
            self.mode = rec.mode_after
            self.status.mode = self.mode
            self.status.loop_index = rec.index + 1
            self.status.last_rmvdpe_pct = rec.rmvdpe_pct
            log.info("%s %d: RMVDPE %.3f %% (MVDPE %.2f mm), mode %s -> %s",
                     "loop" if self.traj.closed else "segment", rec.index + 1,
                     rec.rmvdpe_pct, rec.metrics.mvdpe_mm, rec.mode_before.name,
                     rec.mode_after.name)
            if rec.switched and self.mode is Mode.APPLICATION:
                self.pool.clear()
                self.excitation.reset()
            if self.publisher is not None:
                self.publisher.set_status(self.mode.name, self._status_text(rec))
            if rec.mode_before is Mode.APPLICATION:
                self._application_loops += 1
                n_app = self.stop_after_application_loops
                if n_app and self._application_loops >= n_app:
                    self.request_stop(StopReason.RUN_COMPLETE,
                                      f"{n_app} loop(s) in application mode done")
        elif last:
            self.monitor.discard_loop()
            self._loop_excited = False

    def _adopt_weights(self, t: float) -> None:
        if self.learner is None:
            return
        if self._learner_goal:  # lockstep: the update's result at its due time, not before
            if self.clock.now_s() < self._learner_due_s:
                return
            if not self.learner.wait_finished(self._learner_goal, LOCKSTEP_LEARNER_WAIT_S):
                log.warning("lockstep: the learner's update did not finish within %g s",
                            LOCKSTEP_LEARNER_WAIT_S)
            self._learner_goal = 0
        v = self.learner.poll_new_weights(self.weights)
        if v is not None:
            self.excitation.reset()  # the old model's miss says nothing about the new one
            self._versions.append((v, t))
            self.status.weights_version = v
            log.info("adopted weights version %d at t = %.3f s", v, t)

    def _check_counters(self) -> None:
        """What is being lost, for the live view; a run log that drops rows stops the run
        (recorded data is never lost: the robot is not driven without its record)."""
        st = self.status
        st.run_log_dropped = self.run_log.dropped if self.run_log is not None else 0
        st.tx_dropped = int(getattr(self.drives, "tx_dropped", 0))
        st.rx_bad = int(getattr(self.drives, "rx_bad", 0))
        ts = self.tracker.stats
        bad = ts.crc_errors + ts.framing_errors + ts.error_replies
        if bad > self._tracker_bad_said:  # said when it happens, not only in the summary
            log.warning("tracker: %d damaged or refused repl%s so far (CRC %d, framing %d, "
                        "error replies %d), skipped", bad, "y" if bad == 1 else "ies",
                        ts.crc_errors, ts.framing_errors, ts.error_replies)
            self._tracker_bad_said = bad
        if st.run_log_dropped:
            self.request_stop(StopReason.RECORD_LOST,
                              f"the run log dropped {st.run_log_dropped} row(s): its writer "
                              "cannot keep up with the disk")

    def _check_learner(self) -> None:
        """Follow the supervisor: its restart count, and learning switched off for good."""
        sup = self.supervisor
        if sup is None:
            return
        self.status.learner_restarts = sup.restarts
        if sup.disabled_reason and self.learning:
            self._switch_learning_off(sup.disabled_reason)

    def _switch_learning_off(self, reason: str) -> None:
        """The rest of the run in application mode with the weights it has."""
        self.learning = False
        self._hold = False
        self._learner_goal = 0
        self.monitor.learning_enabled = False
        self.monitor.mode = Mode.APPLICATION
        self.mode = self.status.mode = Mode.APPLICATION
        self.pool.clear()
        self.excitation.reset()
        self._learning_off = self.status.learning_off = reason
        log.error("%s", reason)

    def _log(self, t: float, lateness_us: float, traj_t: float | None = None,
             commanded: np.ndarray | None = None) -> None:
        if self.run_log is None:
            return
        rec = self._rec
        rec.desired[:] = self._xy
        f = self.filter
        rec.filtered[:] = f.position
        rec.measured[:] = self._p_B
        rec.commanded[:] = self.safety.setpoint if commanded is None else commanded
        rec.actual[:] = self.drives.position_mm
        if self.corrector is not None:
            rec.correction[:] = self.corrector.correction_mm
        rec.set_scalars(t, int(self.mode.value), self.status.weights_version, lateness_us,
                        traj_t)
        self.run_log.put(rec)
        self._last_log_t = t

    def _log_stopping(self, lateness_us: float, sent: np.ndarray) -> None:
        """A tick of the stop's ramp in the run log: the setpoint ``sent`` and the encoders
        (the desired tip and the trajectory clock NaN: the trajectory is over)."""
        if self.run_log is None:
            return
        self._xy.fill(math.nan)
        self._log(self._last_log_t + self.cycle_s, lateness_us, math.nan, sent)

    # ------------------------------------------------------------------ stopping

    def _finish(self, stop: Stop, ticks: int) -> None:
        """Bring the rig to the safe state the stop's action names, then close down."""
        action = STOP_ACTIONS.get(stop.reason, StopAction.QUICK_STOP)
        d = self.drives
        if self.publisher is not None:  # other programs hear why the robot stops
            self.publisher.set_status("STOPPING", str(stop))
        if action in (StopAction.RAMP, StopAction.HOLD) and not d.safe_state:
            try:
                self._ramp_to_straight()
            except Exception as exc:  # the drives or the bus failed under the ramp
                log.error("ramp to straight failed (%s: %s): quick stop instead",
                          type(exc).__name__, exc)
        try:
            d.shutdown()
            log.warning("drives quick-stopped and disabled")
        except Exception as exc:
            log.error("drive shutdown: %s", exc)
        if self.run_log is not None:
            try:
                self.run_log.close()
            except Exception as exc:  # the summary still gets written; it says the log's state
                log.error("run log: %s", exc)
        lat, work = self.timer.lateness, self.timer.compute
        self.result = RunResult(
            stop=stop, loops=list(self.monitor.history), ticks=ticks,
            overruns=self.timer.overruns,
            lateness_us={"p50": lat.percentile(50), "p99": lat.percentile(99),
                         "max": lat.max_us} if lat.count else {},
            compute_us={"p50": work.percentile(50), "p99": work.percentile(99),
                        "max": work.max_us} if work.count else {},
            overrun_ticks=self.timer.overrun_ticks(),
            weights_versions=list(self._versions),
            learner_restarts=self.supervisor.restarts if self.supervisor is not None else 0,
            learning_off=self._learning_off,
            record_counts={"run_log_dropped": (self.run_log.dropped if self.run_log is not None
                                               else 0),
                           "drives_tx_dropped": int(getattr(d, "tx_dropped", 0)),
                           "drives_rx_bad": int(getattr(d, "rx_bad", 0))},
            safety_counts={v.name: self.safety.count(v) for v in Verdict},
            filter_counts={"accepted": self.filter.accepted, "gated": self.filter.gated,
                           "stale": self.filter.stale, "missing": self.filter.missing,
                           "reinitialised": self.filter.reinitialised,
                           "jumps": self.filter.jumps,
                           "max_jump_mm": round(self.filter.max_jump_mm, 3)},
            tracker_counts=self._tracker_counts(),
            feedback_counts=dict(self.corrector.counts) if self.corrector is not None else {},
            learning_counts={"holds": self._holds,
                             "held_s": round(self._held_ticks * self.cycle_s, 6),
                             "excited_points": self.excitation.excited_points,
                             "excitation_dropped_ticks": self.excitation.dropped_ticks,
                             "aim_stops": self.excitation.aim_stops,
                             "aims_shown": self.excitation.aims_shown})

    def _tracker_counts(self) -> dict[str, int]:
        """The tracker client's counters, summed over the clients of a line that failed and
        was re-opened; with ``line_lost`` and ``reopened``."""
        counts = dataclasses.asdict(self.tracker.stats)
        for key, value in self._tracker_counts_before.items():
            counts[key] = counts.get(key, 0) + value
        counts["line_lost"] = self.link.losses
        counts["reopened"] = self.link.reconnects
        counts["reference_missing"] = self.tools.reference_missing
        return counts

    def _ramp_to_straight(self) -> None:
        """Ramp the setpoint to the straight pose at the rate limit, ticking as usual."""
        ramp = StraightRamp.from_filter(self.safety, self.rig.safety)
        out = np.empty(4)
        k = 0
        while True:
            done = ramp.step(out)
            lateness = self._wait(k + 1)
            self.drives.poll()
            if self.drives.safe_state:
                return
            self.drives.tick(out)
            self._log_stopping(lateness, out)
            self._done()
            k += 1
            if done:
                break
        for _ in range(round(0.2 * self.rate_hz)):  # let the modules arrive
            lateness = self._wait(k + 1)
            self.drives.poll()
            self.drives.tick(out)
            self._log_stopping(lateness, out)
            self._done()
            k += 1


def positions_from_lengths(zero_plus_s: tuple[float, ...], lengths: list[float],
                           out: np.ndarray) -> None:
    """Module positions p = zero + s - l (mm, + pulls the tendon in) into ``out`` (4,).

    ``zero_plus_s`` and ``lengths`` are four Python floats each: item stores cost less than a
    numpy view and a ufunc call (measured 20 against 52 us, cold).
    """
    out[0] = zero_plus_s[0] - lengths[0]
    out[1] = zero_plus_s[1] - lengths[1]
    out[2] = zero_plus_s[2] - lengths[2]
    out[3] = zero_plus_s[3] - lengths[3]


def _one_tip_call(model) -> Callable[[float, float], list[float]]:
    """The model's batch-1 call, x, y (mm) -> four cable lengths (mm).

    A scripted inverse model's ``infer_one`` (floats in and out: no input tensor, no
    ``nn.Module.__call__``); any other callable, tip (1, 2) -> lengths (1, 4), through a tensor.
    """
    infer = getattr(model, "infer_one", None)
    if infer is not None:
        return infer
    tip = torch.zeros((1, 2), dtype=torch.float32)
    tip_np = tip.numpy()

    def call(x: float, y: float) -> list[float]:
        tip_np[0, 0] = x
        tip_np[0, 1] = y
        return model(tip).tolist()[0]

    return call


def _desired_z(traj: Trajectory, s: float) -> np.ndarray:
    from controller.kinematics import z_exact

    return z_exact(traj.points[:, 0], traj.points[:, 1], s)


#: the stop each cause of the drives' safe state stands for (``Epos4Drives.safe_cause``); an
#: EMCY is named by its code (``Stop.emcy``), every other cause is a drive fault
_SAFE_CAUSE_STOPS = {SafeCause.BUS: StopReason.BUS_ERROR,
                     SafeCause.REBOOTED: StopReason.DRIVE_REBOOTED,
                     SafeCause.HEARTBEAT_LOST: StopReason.HEARTBEAT_LOST,
                     SafeCause.TPDO_LOST: StopReason.TPDO_LOST}


def drive_stop(drives) -> Stop:
    """The stop a drive's safe state stands for, named (``drives``: an ``Epos4Drives`` in
    its safe state): a drive's EMCY by its code, else by the state's ``safe_cause``."""
    reason_text = drives.safe_reason or "drive safe state"
    for i, fault in enumerate(drives.fault):
        if fault is not None:
            return Stop.emcy(drives.node_ids[i], fault.code)
    if getattr(drives, "bus_failed", ""):
        return Stop.of(StopReason.BUS_ERROR, drives.bus_failed)
    reason = _SAFE_CAUSE_STOPS.get(getattr(drives, "safe_cause", SafeCause.NONE),
                                   StopReason.DRIVE_FAULT)
    return Stop.of(reason, reason_text)

