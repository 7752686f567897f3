"""Targets streamed by another program (OpenIGTLink: ``firmware_bridge.igtl``) as setpoints.

A :class:`TargetStream` stands where a :class:`~controller.trajectories.Trajectory` stands in
the control loop: ``position_at`` gives this tick's desired tip, here the newest target
received (a zero-order hold: the loop never waits for the next one). It is an open path with
no end: the run's online learning measures it every ``sample_period_s`` (a "point", the pool's
and the quality monitor's sample) and judges it by the pool's worth of points.

Per tick the loop calls :meth:`poll`: a target with a new sequence number is taken and stamped
with the host's monotonic clock. The sender lives in real time, also when the rig is a lockstep
simulator whose seconds run faster or slower than the wall's, so the watchdog and the pause
rule count real seconds, whatever the sender's timestamps say. Targets are clamped to the
workspace disc (``safety.workspace_radius_mm``; counted in ``clamped``); the safety filter
rate-limits the tendons as for any setpoint. The loop asks :meth:`fresh` before it records a
point: a target older than ``FRESH_S`` is a robot parked on the last one, whose points would
fill the pool with copies of one pair.

Units: mm, s; frame B. Nothing allocates per tick once the first target is in.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np

from controller.rig_config import RigConfig

__all__ = ["FRESH_S", "SAMPLE_PERIOD_S", "TargetSource", "TargetStream"]

#: a measured point every this long (s): the built-in loops' (100 points in 20 s)
SAMPLE_PERIOD_S = 0.2
#: a target older than this (s) is not a streamed path any more: its points are not recorded
FRESH_S = 0.25
#: stands in for the points of a stream, which has no end (the loop counts points in an int)
ENDLESS_POINTS = 2**62


class TargetSource(Protocol):
    """What the stream reads (``firmware_bridge.igtl.server.IgtlServer``)."""

    def latest_target(self) -> tuple[int, float, float, float] | None:
        """(sequence, x, y, z) in mm, frame B, of the newest target; None before the first."""
        ...

    @property
    def stop_request(self) -> str | None:
        """Why the sender asked the run to stop (it is done), or None."""
        ...


class TargetStream:
    """The newest streamed target as the desired tip; see the module's docstring."""

    name = "igtl"
    closed = False
    n_points = ENDLESS_POINTS
    sample_period_s = SAMPLE_PERIOD_S
    loop_period_s = math.inf

    def __init__(self, source: TargetSource, workspace_radius_mm: float, timeout_s: float,
                 first_target_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        if not (workspace_radius_mm > 0 and timeout_s > 0 and first_target_s > 0):
            raise ValueError(f"workspace radius {workspace_radius_mm} mm, timeout {timeout_s} s,"
                             f" first target within {first_target_s} s: all must be positive")
        self.source = source
        self.radius_mm = float(workspace_radius_mm)
        self.timeout_s = float(timeout_s)
        self.first_target_s = float(first_target_s)
        self.clock = clock  # real seconds (the sender's time base)
        self.x_mm = self.y_mm = 0.0  # the target in force (straight until the first one)
        self.z_mm = 0.0  # as sent (the robot's z follows from x and y; kept for the echo)
        self.seq = -1  # its sequence number; -1: none yet
        self.received_s = math.nan  # when it was taken (the clock's s)
        self.received = 0  # targets taken (new sequence numbers seen at a tick)
        self.clamped = 0  # of them, moved onto the workspace's edge

    @classmethod
    def from_rig(cls, rig: RigConfig, source: TargetSource) -> TargetStream:
        return cls(source, rig.safety.workspace_radius_mm, rig.igtl.timeout_s,
                   rig.igtl.first_target_s)

    @property
    def started(self) -> bool:
        """True once a target has come in."""
        return self.seq >= 0

    def poll(self) -> bool:
        """Take the newest target if it is new; True if so."""
        got = self.source.latest_target()
        if got is None or got[0] == self.seq:
            return False
        seq, x, y, z = got[0], float(got[1]), float(got[2]), float(got[3])
        r = math.hypot(x, y)
        if r > self.radius_mm:
            x *= self.radius_mm / r
            y *= self.radius_mm / r
            self.clamped += 1
        self.seq, self.x_mm, self.y_mm, self.z_mm = seq, x, y, z
        self.received_s = self.clock()
        self.received += 1
        return True

    def age_s(self) -> float:
        """Time since the target in force came in (s; inf before the first)."""
        return self.clock() - self.received_s if self.started else math.inf

    def fresh(self) -> bool:
        """True while targets keep coming (the newest at most ``FRESH_S`` old)."""
        return self.age_s() <= FRESH_S

    def timed_out(self) -> bool:
        """The watchdog: no new target for ``timeout_s`` once streaming."""
        return self.age_s() > self.timeout_s

    def position_at(self, t_s: float, out: np.ndarray | None = None) -> np.ndarray:
        """The target in force (x, y) mm; ``t_s`` is not used (the sender keeps the time)."""
        if out is None:
            out = np.empty(2)
        out[0] = self.x_mm
        out[1] = self.y_mm
        return out
