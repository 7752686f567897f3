"""Safety filter on the commanded module positions, stop reasons, and the ramp to straight.

Module positions p_i in mm, + = tendon i pulled in, on the drives' scale (the straight pose is
at ``zero_mm``, the homing result; zero by default). Per tick, in this order:

1. :meth:`SafetyFilter.check_desired` (before the model): a desired tip (x, y) in B that is not
   finite or lies farther than ``workspace_radius_mm`` from the axis is refused; the loop then
   holds (:meth:`SafetyFilter.hold`) instead of running the model.
2. :meth:`SafetyFilter.apply` (after the model): a command that is not finite, or lies outside
   the linear modules' travel [``position_min_mm``, ``position_max_mm``] (no plausible model
   asks for that: the output is garbage), is replaced by the last safe setpoint (held, counted
   with its reason; with ``safety.out_of_travel = "clamp"``, the paper's limit protection for
   experiments with an unconverged model, it is clamped instead). Otherwise it is clamped to
   [``tendon_min_mm``, ``tendon_max_mm``] about
   the zero, and the step from the last safe setpoint is limited to ``tendon_rate_mm_s`` / rate:
   the whole step vector is scaled, so antagonistic tendons stay balanced.
3. A run of more than ``MAX_HOLD_TICKS`` consecutive held ticks asks for a stop
   (:attr:`SafetyFilter.stop_requested`, then :attr:`SafetyFilter.stop_request`), named after
   the last hold's reason; a lost tracker only holds (its action is HOLD), never stops here.

Nothing here allocates per tick (preallocated buffers, out= operations).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum, IntEnum

import numpy as np

from controller.rig_config import RigConfig, SafetyConfig

__all__ = [
    "HOLD_VERDICTS",
    "MAX_HOLD_TICKS",
    "STOP_ACTIONS",
    "SafetyError",
    "SafetyFilter",
    "Stop",
    "StopAction",
    "StopReason",
    "StraightRamp",
    "Verdict",
]

MAX_HOLD_TICKS = 25  # consecutive held ticks (0.1 s at 250 Hz) before a stop is requested


class SafetyError(ValueError):
    """A bad argument to the safety filter or the ramp."""


class Verdict(IntEnum):
    """What the safety filter did on one tick (index of :attr:`SafetyFilter.counts`)."""

    OK = 0  # command passed unchanged
    CLAMPED = 1  # clamped to the tendon displacement limits
    RATE_LIMITED = 2  # step scaled to the rate limit (may also have been clamped)
    HELD_NON_FINITE = 3  # model output not finite: last safe setpoint held
    HELD_OUT_OF_RANGE = 4  # model output beyond the modules' travel: held
    HELD_DESIRED_OUTSIDE = 5  # desired tip outside the workspace or not finite: held
    HELD_TRACKER_LOST = 6  # the loop holds because the tracker is lost
    HELD = 7  # any other hold the loop asks for


HOLD_VERDICTS = frozenset({Verdict.HELD_NON_FINITE, Verdict.HELD_OUT_OF_RANGE,
                           Verdict.HELD_DESIRED_OUTSIDE, Verdict.HELD_TRACKER_LOST,
                           Verdict.HELD})


class StopAction(Enum):
    """How the controller stops."""

    QUICK_STOP = "quick stop"  # CiA 402 quick stop on every drive, then disable
    STOP = "stop"  # drives can no longer be trusted or reached: disable at once
    RAMP = "ramp to straight"  # StraightRamp, then disable the drives
    HOLD = "hold"  # keep the last safe setpoint, stop learning; the run may go on


class StopReason(Enum):
    """Why the controller stopped or holds; the value is the name shown in logs."""

    FOLLOWING_ERROR = "following error"
    EMCY = "drive emergency (EMCY)"
    DRIVE_FAULT = "drive fault state"
    DRIVE_REBOOTED = "drive rebooted"  # boot-up message mid-run: its PDO set-up is gone
    HEARTBEAT_LOST = "heartbeat lost"
    TPDO_LOST = "TPDO lost"
    BUS_ERROR = "CAN bus error"
    TRACKER_LOST = "tracker lost"
    TRACKER_GONE = "tracker lost too long"
    #: a confirmed jump of the measured tip over safety.frame_jump_stop_mm: the frame it is
    #: measured in moved (a bumped camera), the registration is stale: re-register
    TRACKER_FRAME_MOVED = "tracker frame moved"
    NON_FINITE_OUTPUT = "non-finite model output"
    OUT_OF_RANGE_OUTPUT = "model output out of range"
    DESIRED_OUTSIDE = "desired tip outside the workspace"
    SIGINT = "SIGINT"
    SIGTERM = "SIGTERM"
    RUN_COMPLETE = "run complete"
    TARGETS_STOPPED = "streamed targets stopped"  # tdcr run --igtl: the watchdog
    RECORD_LOST = "run log losing rows"
    CRASH = "unexpected error"  # an exception the run did not expect; its type and text follow
    BAD_INPUT = "bad input"  # rig file, arguments, bundle, weights refused before any motion


#: The documented action for each reason (issue 5, item 3).
STOP_ACTIONS: dict[StopReason, StopAction] = {
    StopReason.FOLLOWING_ERROR: StopAction.QUICK_STOP,
    StopReason.EMCY: StopAction.QUICK_STOP,
    StopReason.DRIVE_FAULT: StopAction.QUICK_STOP,
    StopReason.DRIVE_REBOOTED: StopAction.QUICK_STOP,
    StopReason.HEARTBEAT_LOST: StopAction.STOP,
    StopReason.TPDO_LOST: StopAction.STOP,
    StopReason.BUS_ERROR: StopAction.STOP,
    StopReason.TRACKER_LOST: StopAction.HOLD,
    StopReason.TRACKER_GONE: StopAction.RAMP,
    StopReason.TRACKER_FRAME_MOVED: StopAction.RAMP,
    StopReason.NON_FINITE_OUTPUT: StopAction.RAMP,
    StopReason.OUT_OF_RANGE_OUTPUT: StopAction.RAMP,
    StopReason.DESIRED_OUTSIDE: StopAction.RAMP,
    StopReason.SIGINT: StopAction.RAMP,
    StopReason.SIGTERM: StopAction.RAMP,
    StopReason.RUN_COMPLETE: StopAction.RAMP,
    StopReason.TARGETS_STOPPED: StopAction.RAMP,
    StopReason.RECORD_LOST: StopAction.RAMP,
    # ramp where the drives and the bus still allow it, else quick stop and disable
    StopReason.CRASH: StopAction.RAMP,
    StopReason.BAD_INPUT: StopAction.STOP,  # found before the drives were enabled
}

_HOLD_REASON = {
    Verdict.HELD_NON_FINITE: StopReason.NON_FINITE_OUTPUT,
    Verdict.HELD_OUT_OF_RANGE: StopReason.OUT_OF_RANGE_OUTPUT,
    Verdict.HELD_DESIRED_OUTSIDE: StopReason.DESIRED_OUTSIDE,
    Verdict.HELD_TRACKER_LOST: StopReason.TRACKER_LOST,
}
# holds that end the run when they last; a lost tracker only holds (the loop decides)
_STOPPING_HOLDS = frozenset(v for v, r in _HOLD_REASON.items()
                            if STOP_ACTIONS[r] is not StopAction.HOLD)


@dataclass(frozen=True)
class Stop:
    """A named stop: reason, the action it calls for, and details (node, EMCY code, text)."""

    reason: StopReason
    action: StopAction
    detail: str = ""
    node_id: int | None = None
    code: int | None = None

    @classmethod
    def of(cls, reason: StopReason, detail: str = "", node_id: int | None = None) -> Stop:
        """A stop with the documented action of ``reason``."""
        return cls(reason, STOP_ACTIONS[reason], detail, node_id)

    @classmethod
    def emcy(cls, node_id: int, code: int) -> Stop:
        """A stop for an EMCY of ``node_id``, named by its code (0x8611 is a following error)."""
        from firmware_bridge.emcy import emcy_name

        reason = StopReason.FOLLOWING_ERROR if code == 0x8611 else StopReason.EMCY
        return cls(reason, STOP_ACTIONS[reason], f"0x{code:04X} {emcy_name(code)}", node_id,
                   code)

    @classmethod
    def crash(cls, exc: BaseException, where: str) -> Stop:
        """A stop for an exception ``exc`` raised ``where`` (e.g. "in the cycle")."""
        return cls.of(StopReason.CRASH, f"{type(exc).__name__} {where}: {exc}")

    def __str__(self) -> str:
        where = f" on node {self.node_id}" if self.node_id is not None else ""
        what = f": {self.detail}" if self.detail else ""
        return f"{self.reason.value}{where}{what} -> {self.action.value}"


def _vec4(name: str, value: object) -> np.ndarray:
    arr = np.array(value, dtype=float).reshape(-1)
    if arr.shape != (4,) or not np.all(np.isfinite(arr)):
        raise SafetyError(f"{name} must be 4 finite module positions in mm, got {value!r}")
    return arr


class SafetyFilter:
    """Per-tick limits on the commanded module positions (mm, + = pulled in).

    ``rate_hz`` defaults to the rig's loop rate; ``zero_mm`` (4,) is the straight pose on the
    drives' scale; ``initial_mm`` (4,) the first safe setpoint (default: the zero).
    """

    def __init__(self, rig: RigConfig, *, rate_hz: float | None = None,
                 zero_mm: np.ndarray | None = None, initial_mm: np.ndarray | None = None) -> None:
        sc: SafetyConfig = rig.safety
        rate = float(rig.loop.rate_hz if rate_hz is None else rate_hz)
        if not (math.isfinite(rate) and rate > 0):
            raise SafetyError(f"rate_hz = {rate_hz!r}: must be a positive number")
        self.rate_hz = rate
        self.zero_mm = _vec4("zero_mm", np.zeros(4) if zero_mm is None else zero_mm)
        self.travel_lo = float(rig.drives.position_min_mm)  # drive software limits
        self.travel_hi = float(rig.drives.position_max_mm)
        # clamp limits on the drive scale, never beyond the travel
        self.lo = np.maximum(self.zero_mm + sc.tendon_min_mm, self.travel_lo)
        self.hi = np.minimum(self.zero_mm + sc.tendon_max_mm, self.travel_hi)
        self.max_step_mm = sc.tendon_rate_mm_s / rate
        self.clamp_out_of_travel = sc.out_of_travel == "clamp"
        self.workspace_r2 = sc.workspace_radius_mm ** 2
        self.setpoint = np.empty(4)  # the last safe setpoint (read it, do not write it)
        self.counts = [0] * len(Verdict)  # ticks per Verdict
        self.hold_streak = 0
        self.last_hold: Verdict | None = None
        self.lo.setflags(write=False)
        self.hi.setflags(write=False)
        self._cmd = np.empty(4)
        self._lo4 = tuple(float(v) for v in self.lo)
        self._hi4 = tuple(float(v) for v in self.hi)
        self.reset(self.zero_mm if initial_mm is None else initial_mm)

    def reset(self, setpoint_mm: np.ndarray) -> None:
        """Set the last safe setpoint (e.g. the measured positions when the drives enable)."""
        p = _vec4("setpoint_mm", setpoint_mm)
        if np.any(p < self.travel_lo) or np.any(p > self.travel_hi):
            raise SafetyError(f"setpoint {p.tolist()} mm lies outside the modules' travel "
                              f"[{self.travel_lo}, {self.travel_hi}] mm")
        self.setpoint[:] = p
        self.hold_streak = 0

    def check_desired(self, x_mm: float, y_mm: float) -> bool:
        """True when the desired tip (x, y) in B is finite and within the workspace radius.

        A refusal is not counted here; the loop counts it by holding with
        ``Verdict.HELD_DESIRED_OUTSIDE``."""
        r2 = x_mm * x_mm + y_mm * y_mm
        return math.isfinite(r2) and r2 <= self.workspace_r2

    def hold(self, verdict: Verdict = Verdict.HELD) -> Verdict:
        """Hold the last safe setpoint (:attr:`setpoint` unchanged) this tick, counted under
        ``verdict``; returns it."""
        if verdict not in HOLD_VERDICTS:
            raise SafetyError(f"{verdict!r} is not a hold verdict")
        self.counts[verdict] += 1
        self.hold_streak += 1
        self.last_hold = verdict
        return verdict

    def _in_travel(self, c0: float, c1: float, c2: float, c3: float) -> bool:
        return self.travel_lo <= min(c0, c1, c2, c3) and max(c0, c1, c2, c3) <= self.travel_hi

    def within_travel(self, commanded_mm: np.ndarray) -> bool:
        """True when a command (4,) mm is finite and within the modules' travel, i.e. one that
        :meth:`apply` would neither hold as non-finite nor as out of range; counts nothing."""
        c0, c1 = commanded_mm.item(0), commanded_mm.item(1)
        c2, c3 = commanded_mm.item(2), commanded_mm.item(3)
        isf = math.isfinite
        return isf(c0) and isf(c1) and isf(c2) and isf(c3) and self._in_travel(c0, c1, c2, c3)

    def apply(self, commanded_mm: np.ndarray) -> Verdict:
        """Filter the model's command (4,) mm into :attr:`setpoint`; returns what was done."""
        cmd = self._cmd
        np.copyto(cmd, commanded_mm)  # any float dtype (a float32 model output) -> float64
        # four tendons: Python floats beat a dozen tiny numpy calls, and numpy reductions
        # (min, max, any) would allocate on every tick
        c0, c1, c2, c3 = cmd.item(0), cmd.item(1), cmd.item(2), cmd.item(3)
        isf = math.isfinite
        if not (isf(c0) and isf(c1) and isf(c2) and isf(c3)):
            return self.hold(Verdict.HELD_NON_FINITE)
        if not self._in_travel(c0, c1, c2, c3) and not self.clamp_out_of_travel:
            return self.hold(Verdict.HELD_OUT_OF_RANGE)
        verdict = Verdict.OK
        (l0, l1, l2, l3), (h0, h1, h2, h3) = self._lo4, self._hi4
        if (c0 < l0 or c1 < l1 or c2 < l2 or c3 < l3
                or c0 > h0 or c1 > h1 or c2 > h2 or c3 > h3):
            c0 = min(max(c0, l0), h0)
            c1 = min(max(c1, l1), h1)
            c2 = min(max(c2, l2), h2)
            c3 = min(max(c3, l3), h3)
            verdict = Verdict.CLAMPED
        sp = self.setpoint
        s0, s1, s2, s3 = sp.item(0), sp.item(1), sp.item(2), sp.item(3)
        d0, d1, d2, d3 = c0 - s0, c1 - s1, c2 - s2, c3 - s3
        largest = max(abs(d0), abs(d1), abs(d2), abs(d3))
        if largest > self.max_step_mm:
            k = self.max_step_mm / largest
            d0, d1, d2, d3 = d0 * k, d1 * k, d2 * k, d3 * k
            verdict = Verdict.RATE_LIMITED
        sp[0], sp[1], sp[2], sp[3] = s0 + d0, s1 + d1, s2 + d2, s3 + d3
        self.counts[verdict] += 1
        self.hold_streak = 0
        return verdict

    @property
    def stop_requested(self) -> bool:
        """True when more than ``MAX_HOLD_TICKS`` ticks in a row were held for a reason that
        stops the run (per tick: no allocation; then read :attr:`stop_request`)."""
        return (self.hold_streak > MAX_HOLD_TICKS and self.last_hold is not None
                and self.last_hold in _STOPPING_HOLDS)

    @property
    def stop_request(self) -> Stop | None:
        """The named stop that :attr:`stop_requested` asks for, else None."""
        if not self.stop_requested:
            return None
        reason = _HOLD_REASON[self.last_hold]  # type: ignore[index]
        return Stop.of(reason, f"{self.hold_streak} ticks held")

    def count(self, verdict: Verdict) -> int:
        """Ticks that ended with ``verdict``."""
        return self.counts[verdict]


class StraightRamp:
    """Straight-line ramp of the setpoint from ``start_mm`` to the straight pose ``zero_mm``.

    It takes ``stop_ramp_s``, or longer when that would exceed the rate limit
    ``tendon_rate_mm_s`` on the farthest tendon; all tendons arrive together. One :meth:`step`
    per tick at ``rate_hz``.
    """

    def __init__(self, start_mm: np.ndarray, safety: SafetyConfig, rate_hz: float,
                 zero_mm: np.ndarray | None = None) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise SafetyError(f"rate_hz = {rate_hz!r}: must be a positive number")
        self.start = _vec4("start_mm", start_mm)
        self.zero = _vec4("zero_mm", np.zeros(4) if zero_mm is None else zero_mm)
        dist = float(np.max(np.abs(self.zero - self.start)))
        self.duration_s = max(safety.stop_ramp_s, dist / safety.tendon_rate_mm_s)
        self.ticks = max(1, math.ceil(self.duration_s * rate_hz - 1e-9))
        self.k = 0

    @classmethod
    def from_filter(cls, sf: SafetyFilter, safety: SafetyConfig) -> StraightRamp:
        """A ramp from the filter's last safe setpoint to its zero."""
        return cls(sf.setpoint, safety, sf.rate_hz, sf.zero_mm)

    @property
    def done(self) -> bool:
        """True once the setpoint has reached the straight pose."""
        return self.k >= self.ticks

    def step(self, out: np.ndarray) -> bool:
        """Write the next setpoint (4,) mm into ``out``; True when it is the straight pose."""
        if self.k < self.ticks:
            self.k += 1
        frac = self.k / self.ticks
        np.subtract(self.zero, self.start, out=out)
        np.multiply(out, frac, out=out)
        np.add(out, self.start, out=out)
        return self.k >= self.ticks
