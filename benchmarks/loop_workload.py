"""The control loop's in-process tick work, for ``benchmarks.loop --workload loop``.

What :class:`controller.loop.control_loop.ControlLoop` does per tick between the bus and serial
reads and writes, in its order and with its own objects: a tracker frame every 60 Hz (registration T
-> B, ``TipFilter.fuse``), ``TipFilter.predict``, ``CachePool.push_positions``,
``Trajectory.position_at``, ``SafetyFilter.check_desired``, the scripted CCMINN (1, 2) -> (1, 4),
module positions p = zero + s - l, ``SafetyFilter.apply``, the run-log row filled and put into a
:class:`~controller.records.run_log.RunLog` whose writer thread writes a CSV in a temporary folder.
Left out: ``Epos4Drives.poll`` / ``tick`` and ``NdiClient.poll`` / ``request`` (I/O; measured by
``benchmarks.bridge`` and ``benchmarks.ndi_roundtrip``), and the once-per-point monitor and pool
work (``benchmarks.tick_components``).

``parts`` (optional) times each step per tick (perf_counter_ns, ~0.1 us each) into
:class:`~controller.loop.latency_histogram.LatencyHistogram` objects, to tell which parts a cold
tick spends its time in.
"""

from __future__ import annotations

import math
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from controller.loop.control_loop import positions_from_lengths
from controller.loop.latency_histogram import LatencyHistogram
from controller.model_names import DEFAULT_INVERSE_MODEL

__all__ = ["PARTS", "LoopWorkload"]

PARTS = ("tracker_filter", "pool_encoders", "setpoint", "model", "safety", "log")
TRACKER_HZ = 60.0


class LoopWorkload:
    """``tick(k, t)`` with the loop's in-process work at ``rate_hz``; ``close()`` when done."""

    def __init__(self, rate_hz: float = 250.0, time_parts: bool = False,
                 rig: Any = None) -> None:
        import torch

        from controller.loop.safety import SafetyFilter
        from controller.loop.tip_filter import Registration, TipFilter
        from controller.models import make_inverse_model, script_and_warm
        from controller.modes import Mode
        from controller.records.run_log import RunLog, TickRecord
        from controller.rig_config import load_rig
        from controller.trajectories import make_trajectory

        torch.set_num_threads(1)  # as the loop process runs it
        self.rig = rig = rig or load_rig()
        self.rate_hz = float(rate_hz)
        s, D = rig.robot.length_mm, rig.robot.tendon_radius_mm
        self.s = s
        model = make_inverse_model(DEFAULT_INVERSE_MODEL, s, D, seed=0)
        self.model = script_and_warm(model, torch.tensor([[42.0, -17.0]]), warmup=30)
        self._infer = self.model.infer_one  # as ControlLoop calls it
        self.zero = np.full(4, 5.0)
        self.filter = TipFilter.from_rig(rig)
        self.registration = Registration.identity((0.0, 0.0, 0.0))
        self.safety = SafetyFilter(rig, zero_mm=self.zero, initial_mm=self.zero)
        from controller.learning.cache_pool import CachePool

        self.pool = CachePool.from_rig(rig, self.zero)
        self.traj = make_trajectory("circle", 100)
        self._tmp = tempfile.TemporaryDirectory(prefix="tdcr-loop-workload-")
        self.run_log = RunLog(Path(self._tmp.name) / "run.csv")
        self.mode_value = int(Mode.LEARNING.value)
        # preallocated, as in ControlLoop
        self._xy = np.empty(2)
        self._last_x = self._last_y = 0.0
        self._cmd = np.empty(4)
        self._zero_plus_s = self.zero + s
        self._zs = tuple(float(v) for v in self._zero_plus_s)
        self._p_B = np.empty(3)
        self._q = np.array([1.0, 0.0, 0.0, 0.0])
        self._p_T = np.empty(3)
        self._actual = self.zero.copy()
        self._rec = TickRecord()
        self._next_frame_s = 0.0
        self._frame = 1000
        self.frames = 0  # tracker frames fused
        self._rng = np.random.default_rng(0)
        self._noise = self._rng.normal(0.0, 0.25, (4096, 3))
        self.parts = {p: LatencyHistogram() for p in PARTS} if time_parts else None

    def prewarm(self) -> None:
        """The model once on the last input, result unused (``ControlLoop._prewarm``)."""
        self._infer(self._last_x, self._last_y)

    def close(self) -> None:
        """Stop the run log's writer and remove its folder."""
        self.run_log.close()
        self._tmp.cleanup()

    def __call__(self, k: int, deadline_s: float) -> None:
        """One tick: k is the tick index, the loop's time is k / rate (s)."""
        clock = time.perf_counter_ns
        parts = self.parts
        t = k / self.rate_hz
        t0 = clock()
        # tracker -> filter: a 60 Hz frame arrives on about every fourth tick
        if t >= self._next_frame_s:
            self._next_frame_s = max(self._next_frame_s + 1.0 / TRACKER_HZ, t - 0.5 / TRACKER_HZ)
            self._frame += 1
            self.frames += 1
            a = 2.0 * math.pi * t / self.traj.loop_period_s
            n = self._noise[self._frame & 4095]
            self._p_T[0] = 60.0 * math.cos(a) + n[0]
            self._p_T[1] = 60.0 * math.sin(a) + n[1]
            self._p_T[2] = 190.0 + n[2]
            self.registration.tracker_to_base(self._p_T, self._q, out=self._p_B)
            self.filter.fuse(self._frame, self._p_B, t)
        self.filter.predict(t)
        t1 = clock()
        self.pool.push_positions(t, self._actual)
        t2 = clock()
        self.traj.position_at(t, out=self._xy)
        t3 = clock()
        x, y = float(self._xy[0]), float(self._xy[1])
        if self.safety.check_desired(x, y):
            self._last_x = x
            self._last_y = y
            # inference mode in the loop thread, as ControlLoop._command
            positions_from_lengths(self._zs, self._infer(x, y), self._cmd)
            t4 = clock()
            self.safety.apply(self._cmd)
        else:  # pragma: no cover - the circle lies inside the workspace
            t4 = clock()
        t5 = clock()
        rec = self._rec
        rec.desired[:] = self._xy
        rec.filtered[:] = self.filter.position
        rec.measured[:] = self._p_B
        rec.commanded[:] = self.safety.setpoint
        rec.actual[:] = self._actual
        rec.set_scalars(t, self.mode_value, 0, 0.0)
        self.run_log.put(rec)
        t6 = clock()
        if parts is not None:
            for name, a_ns, b_ns in (("tracker_filter", t0, t1), ("pool_encoders", t1, t2),
                                     ("setpoint", t2, t3), ("model", t3, t4),
                                     ("safety", t4, t5), ("log", t5, t6)):
                parts[name].record_us((b_ns - a_ns) * 1e-3)

    def parts_summary(self) -> dict[str, dict[str, float]] | None:
        """Median and p99 (us) of each timed part, or None when not timed."""
        if self.parts is None:
            return None
        return {name: {"us_median": h.percentile(50), "us_p99": h.percentile(99)}
                for name, h in self.parts.items() if h.count}
