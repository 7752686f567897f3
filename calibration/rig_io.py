"""The rig as calibration sees it: four drives to tick, a tracker to read, safe moves.

:class:`RigIO` wraps the real driver (``firmware_bridge.epos4.Epos4Drives``) and the NDI client
(``firmware_bridge.ndi.client.NdiClient``); on ``tdcr sim`` they talk to the emulators over the
same transports. One :meth:`RigIO.tick` is one control cycle: targets out (RPDO + SYNC), then the
drives' replies are read and the tracker is polled (a pipelined request per tick, never waiting).

Clock: with ``lockstep=True`` every SYNC is one cycle of simulated time, so a tick waits for the
four TPDOs of its SYNC (the plant has stepped by then); durations are counted in ticks and
reported as ``ticks / rate`` seconds of robot time (``tdcr sim --lockstep`` runs the drives'
heartbeat timers on simulated time too, so ticks may come as fast as the simulator answers;
``min_tick_wall_s`` can space them). In real time a tick sleeps to its absolute deadline.

The drives expect SYNC and the master's heartbeat all the time: between routines keep ticking
(``hold``), and run anything slow through ``run_while_holding``.

Units: module positions in mm (+ = tendon pulled in), currents in mA, tracker positions in mm in
the measurement frame M, quaternions (q0, qx, qy, qz) rotation M <- marker. M is the tracker
frame T, or, with a reference tool fixed to the robot's base (``[tracker] reference_rom``), the
reference tool's frame R: the tip marker's pose relative to it
(``controller.loop.tool_pose``), so every calibration step (pre-flight, registration, latency,
collection) works on that pose, and the registration maps R, not T, to the base.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from controller.loop.tool_pose import ToolFrames, ToolRead

__all__ = [
    "DEFAULT_MOVE_SPEED_MM_S",
    "RigIO",
    "RigIOError",
    "StopRequested",
    "TrackerFrameData",
]

DEFAULT_MOVE_SPEED_MM_S = 5.0  # ramp rate of calibration moves (want: calibration.move_speed_mm_s)
SETTLE_TICKS = 3  # ticks held after a ramp so the position loop has caught up
TPDO_WAIT_S = 0.5  # lockstep: longest wait for the TPDOs of one SYNC
# lockstep: the driver declares a drive lost after heartbeat_ms / cycle + timeout_cycles cycles
# without its heartbeat, which the emulator sends on the wall clock: ticks much faster than real
# time would read as a lost heartbeat, so a tick takes at least this fraction of a cycle


T = TypeVar("T")


class StopRequested(RuntimeError):
    """A person asked the run to stop (a signal) while calibration was moving the robot."""


class RigIOError(RuntimeError):
    """The rig stopped answering, a drive faulted, or a move was refused; names the cause."""


@dataclass(frozen=True)
class TrackerFrameData:
    """One tracker frame of the tip tool: position (3,) mm in the measurement frame M (T, or
    the reference tool's R), quaternion (4,) M <- marker; NaN when not ``visible`` (the tip
    marker, or the reference tool: ``reference_missing``, is missing)."""

    frame_number: int
    position_mm: np.ndarray
    quaternion: np.ndarray
    visible: bool
    out_of_volume: bool
    tick: int  # RigIO tick at which it arrived
    time_s: float  # RigIO.clock_s of that tick
    reference_missing: bool = False  # the tip was seen, the reference tool was not


class RigIO:
    """Drives + tracker for calibration routines (the caller brings both up and owns them).

    ``drives``: an ``Epos4Drives`` after ``bring_up()``; ``tracker``: an ``NdiClient`` that is
    tracking (or None); ``tools``: the tools' port handles (``ToolHandles``, as
    ``connect_from_rig`` returns them; with a reference tool the frames are the tip relative to
    it); None: the first tool in each reply, in the tracker frame.
    """

    def __init__(self, drives: Any, tracker: Any | None, rig: Any, *, lockstep: bool,
                 tools: Any | None = None, reply_mode: str | None = None,
                 min_tick_wall_s: float | None = None,
                 stop_requested: Callable[[], str] | None = None) -> None:
        self.drives = drives
        # asked before every tick: a non-empty answer (why) ends the routine with StopRequested
        self.stop_requested = stop_requested
        self.tracker = tracker
        self.rig = rig
        self.lockstep = bool(lockstep)
        self.tools = ToolFrames(tools)
        self.reply_mode = reply_mode or rig.tracker.reply_mode
        self.rate_hz = float(rig.loop.rate_hz)
        self.cycle_s = 1.0 / self.rate_hz
        self.min_tick_wall_s = 0.0 if min_tick_wall_s is None else float(min_tick_wall_s)
        d = rig.drives
        self.position_min_mm = float(d.position_min_mm)
        self.position_max_mm = float(d.position_max_mm)
        self.max_speed_mm_s = float(d.max_velocity_mm_s)
        self.ticks = 0
        self.clock_s = 0.0  # the host time of the current tick (robot_time_s in lockstep)
        self._t_made = time.monotonic()
        self.targets_mm = np.array(drives.position_mm, dtype=float)
        self.frames: list[TrackerFrameData] = []  # every new frame since the last clear
        self.last_frame: TrackerFrameData | None = None
        self._last_frame_number: int | None = None
        self._next_wall = time.monotonic()

    # ------------------------------------------------------------------ clock

    @property
    def robot_time_s(self) -> float:
        """Robot time since this object was made: ticks / rate (simulated s in lockstep)."""
        return self.ticks * self.cycle_s

    def seconds_to_ticks(self, seconds: float) -> int:
        """Whole ticks covering ``seconds`` of robot time (at least 1)."""
        if not math.isfinite(seconds) or seconds < 0:
            raise RigIOError(f"duration {seconds!r} s must be finite and >= 0")
        return max(1, round(seconds * self.rate_hz))

    # ------------------------------------------------------------------ one cycle

    def tick(self, targets_mm: Sequence[float] | np.ndarray | None = None) -> None:
        """One cycle: send ``targets_mm`` (4,) mm (None: hold), read drives and tracker.
        Raises StopRequested when ``stop_requested`` says so (nothing is sent then)."""
        if self.stop_requested is not None:
            why = self.stop_requested()
            if why:
                raise StopRequested(why)
        if targets_mm is not None:
            t = self._checked(targets_mm)
            self.targets_mm[:] = t
        now = time.monotonic()
        if now < self._next_wall:
            time.sleep(self._next_wall - now)
        if self.lockstep:
            self._next_wall = time.monotonic() + self.min_tick_wall_s
        else:  # absolute deadlines; after a stall no burst of catch-up ticks
            self._next_wall = max(self._next_wall + self.cycle_s, time.monotonic())
        self.drives.tick(self.targets_mm)
        self.ticks += 1
        # in real time a stalled tick is not caught up, so ticks / rate falls behind the clock
        # the tracker's frames keep: what dates frames against encoders is the clock's time
        self.clock_s = self.ticks * self.cycle_s if self.lockstep \
            else time.monotonic() - self._t_made
        if self.lockstep:
            self._wait_tpdos()
        else:
            self.drives.poll()
        self._read_tracker()
        if self.drives.safe_state:
            raise RigIOError(f"drives entered the safe state: {self.drives.safe_reason}")

    def _wait_tpdos(self) -> None:
        if not self.drives.wait_for_tpdos(TPDO_WAIT_S):
            raise RigIOError(f"no TPDO from node(s) {self.drives.late_nodes()} within "
                             f"{TPDO_WAIT_S:g} s of a SYNC (is tdcr sim running in lockstep on "
                             "this bus?)")

    def _read_tracker(self) -> None:
        if self.tracker is None:
            return
        sample = self.tracker.poll()
        self.tracker.request(self.reply_mode)
        if self.lockstep:
            # simulated time only moves with our SYNCs: the reply comes before the next SYNC,
            # so its frame is of this tick's simulated time whatever the machine's speed
            self.tracker.wait_reply()
        if sample is None:
            return
        tf = self.tools
        seen = tf.read(sample.reply)
        if seen is ToolRead.NOT_LISTED or tf.frame_number == self._last_frame_number:
            return
        self._last_frame_number = tf.frame_number
        visible = seen is ToolRead.OK
        pos = tf.position.copy() if visible else np.full(3, np.nan)
        quat = tf.quaternion.copy() if visible else np.full(4, np.nan)
        frame = TrackerFrameData(int(tf.frame_number), pos, quat, visible, tf.out_of_volume,
                                 self.ticks, self.clock_s,
                                 reference_missing=seen is ToolRead.REFERENCE_MISSING)
        self.last_frame = frame
        self.frames.append(frame)

    def _checked(self, targets_mm: Sequence[float] | np.ndarray) -> np.ndarray:
        t = np.asarray(targets_mm, dtype=float)
        if t.shape != (4,):
            raise RigIOError(f"targets must be 4 module positions in mm, got shape {t.shape}")
        if not np.all(np.isfinite(t)):
            raise RigIOError(f"targets must be finite, got {t.tolist()} mm")
        lo, hi = self.position_min_mm, self.position_max_mm
        bad = np.flatnonzero((t < lo) | (t > hi))
        if bad.size:
            i = int(bad[0])
            raise RigIOError(f"tendon {i + 1} target {t[i]:.3f} mm is outside the module's "
                             f"software limits [{lo:g}, {hi:g}] mm (drives.position_min_mm/"
                             "position_max_mm)")
        return t

    # ------------------------------------------------------------------ readings

    @property
    def position_mm(self) -> np.ndarray:
        """Encoder module positions (4,) mm, a copy."""
        return np.array(self.drives.position_mm, dtype=float)

    @property
    def current_ma(self) -> np.ndarray:
        """Motor currents (4,) mA, a copy (the drives send it every few SYNCs)."""
        return np.array(self.drives.current_ma, dtype=float)

    def clear_frames(self) -> None:
        """Forget the frames collected so far (``frames`` collects from now)."""
        self.frames = []

    # ------------------------------------------------------------------ helpers

    def hold(self, seconds: float) -> None:
        """Hold the current targets for ``seconds`` of robot time."""
        for _ in range(self.seconds_to_ticks(seconds)):
            self.tick(None)

    def move_to(self, targets_mm: Sequence[float] | np.ndarray,
                speed_mm_s: float = DEFAULT_MOVE_SPEED_MM_S, settle_ticks: int = SETTLE_TICKS
                ) -> None:
        """Ramp every module in a straight line to ``targets_mm`` (4,) mm, the fastest at
        ``speed_mm_s``, then hold ``settle_ticks`` ticks."""
        goal = self._checked(targets_mm)
        if not (math.isfinite(speed_mm_s) and 0 < speed_mm_s <= self.max_speed_mm_s):
            raise RigIOError(f"move speed {speed_mm_s!r} mm/s must be in (0, "
                             f"{self.max_speed_mm_s:g}] (drives.max_velocity_mm_s)")
        start = self.targets_mm.copy()
        dist = float(np.max(np.abs(goal - start)))
        steps = max(1, math.ceil(dist / (speed_mm_s * self.cycle_s)))
        for k in range(1, steps + 1):
            self.tick(start + (goal - start) * (k / steps))
        for _ in range(settle_ticks):
            self.tick(None)

    def run_while_holding(self, fn: Callable[[], T]) -> T:
        """Run ``fn`` (a computation) in a thread while ticking a hold, so the drives keep
        getting SYNC and the master heartbeat; return its result or raise its exception."""
        box: dict[str, Any] = {}

        def work() -> None:
            from controller.loop.realtime import compute_priority

            # below the ticking thread and the master heartbeat, never preempted by other
            # processes while it holds the GIL they need (see compute_priority)
            compute_priority()
            try:
                box["result"] = fn()
            except BaseException as exc:  # handed to the caller's thread
                box["error"] = exc

        th = threading.Thread(target=work, name="calibration-compute", daemon=True)
        th.start()
        while th.is_alive():
            self.tick(None)
        th.join()
        if "error" in box:
            raise box["error"]
        return box["result"]
