"""Data collection on the rig: the paper's six circles, recorded through :class:`RigIO`.

From the calibrated zero the robot is driven along the six circles of 36 ... 216 mm diameter
(``datasets.six_circle_counts`` samples each, 4,025 in all): the desired tip (x, y) in frame B
is turned into module targets by the constant-curvature inverse (eq. (7), exact z) from the
zero, one interpolated target per tick, so the tip moves continuously at constant speed along
each circle. Moves between circles ramp in module space (``RigIO.move_to``). The per-tick
tendon step never exceeds ``COLLECT_RATE_FRACTION`` of the safety rate limit
(``safety.tendon_rate_mm_s`` and ``drives.max_velocity_mm_s``): a circle that would need more
is run slower.

Recorded per tick: encoder module positions; per tracker frame: the marker pose (frame T) and
its frame number. Offline, the frames of each circle are mapped to the tip in frame B with the
registration (``Registration.tip_in_base``), timed by their frame numbers (the tracker's clock,
offset to the host clock, ``RigIO.clock_s``, by the median arrival delay less the tracker latency
and the reply pipeline), and smoothed with a constant-velocity Kalman filter and filterpy's RTS
smoother. A sample pairs the smoothed tip at the tick where the desired point was commanded with the
encoders read at that tick; the cable lengths are l_i = s - (p_i - zero_i) (mm). The result is a
:class:`controller.records.dataset.Dataset`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calibration.registration import Registration
from calibration.rig_io import DEFAULT_MOVE_SPEED_MM_S, RigIO
from controller.kinematics import cable_lengths_from_tip
from controller.records.dataset import Dataset, random_split
from controller.trajectories import (
    DATA_COLLECTION_DIAMETERS_MM,
    SIX_CIRCLE_SAMPLES,
    circle,
    six_circle_counts,
)

__all__ = [
    "COLLECT_RATE_FRACTION",
    "CollectionConfig",
    "CollectionError",
    "CollectionRecord",
    "CollectionResult",
    "collect_six_circles",
    "module_targets",
    "plan",
    "smooth_track",
    "to_dataset",
]

COLLECT_RATE_FRACTION = 0.8  # of the safety / drive rate limit, per tick
DEFAULT_SAMPLE_PERIOD_S = 0.1  # robot time between two samples along a circle
SETTLE_S = 0.3  # hold at a circle's first point before recording (friction, tracker latency)
SMOOTH_ACCEL_MM_S2 = 100.0  # white-noise acceleration of the smoother's constant-velocity model
REPLY_TICKS = 1  # a tracking request is answered at the next tick's poll at the earliest
MAX_GAP_FRAMES = 6  # a sample further than this many frame periods from a frame is dropped
#                    (a tracker reply can come late and skip frames; the smoother bridges it)


class CollectionError(RuntimeError):
    """Data collection was refused or produced no usable data; the message says why."""


@dataclass(frozen=True)
class CollectionConfig:
    """Six-circle collection: ``total`` samples over ``diameters_mm`` (mm), one every
    ``sample_period_s`` (robot time) along a circle; moves between circles at
    ``move_speed_mm_s``."""

    total: int = SIX_CIRCLE_SAMPLES
    diameters_mm: tuple[float, ...] = tuple(DATA_COLLECTION_DIAMETERS_MM)
    sample_period_s: float = DEFAULT_SAMPLE_PERIOD_S
    move_speed_mm_s: float = DEFAULT_MOVE_SPEED_MM_S
    train_fraction: float = 0.8
    seed: int = 0

    def __post_init__(self) -> None:
        if not 100 <= int(self.total) <= 1_000_000:
            raise CollectionError(f"total = {self.total}: need 100 ... 1e6 samples (at least "
                                  "3 on the smallest circle)")
        if not self.diameters_mm or any(not (math.isfinite(d) and d > 0)
                                        for d in self.diameters_mm):
            raise CollectionError(f"diameters_mm = {self.diameters_mm}: need positive mm")
        if not (math.isfinite(self.sample_period_s) and 0.004 <= self.sample_period_s <= 10):
            raise CollectionError(f"sample_period_s = {self.sample_period_s}: must be in "
                                  "[0.004, 10] s")


@dataclass
class CollectionRecord:
    """What one circle run recorded (raw; :func:`to_dataset` makes the samples)."""

    group: int
    desired_mm: np.ndarray  # (n, 2) the circle's points, frame B
    sample_times_s: np.ndarray  # (n,) RigIO.clock_s of the tick point j was commanded at
    module_mm: np.ndarray  # (n, 4) encoders at those ticks
    frame_numbers: np.ndarray  # (m,) tracker frame numbers (visible frames)
    frame_times_s: np.ndarray  # (m,) RigIO.clock_s of the tick each frame arrived at
    marker_mm: np.ndarray  # (m, 3) marker position, frame T
    marker_quat: np.ndarray  # (m, 4) T <- M
    missing_frames: int = 0


@dataclass
class CollectionResult:
    """Raw records of every circle, the zero they were driven from, robot time used."""

    records: list[CollectionRecord]
    zero_mm: np.ndarray
    duration_s: float
    ticks_per_sample: list[int] = field(default_factory=list)


def module_targets(zero_mm: Sequence[float], tips_xy_mm: np.ndarray, s_mm: float,
                   D_mm: float) -> np.ndarray:
    """Module positions (n, 4) mm for desired tips (n, 2) mm in B: zero + (s - l_CC)."""
    p = np.asarray(tips_xy_mm, float).reshape(-1, 2)
    lengths = cable_lengths_from_tip(p[:, 0], p[:, 1], s_mm, D_mm, exact=True)
    return np.asarray(zero_mm, float) + (s_mm - np.asarray(lengths, float))


def _dense(points: np.ndarray, ticks_per_sample: int) -> np.ndarray:
    """Closed loop through ``points`` (n, 2), ``ticks_per_sample`` linear steps per segment,
    ending back at the first point: (n * tps + 1, 2)."""
    nxt = np.roll(points, -1, axis=0)
    u = np.arange(ticks_per_sample) / ticks_per_sample
    seg = points[:, None, :] + (nxt - points)[:, None, :] * u[None, :, None]
    return np.vstack([seg.reshape(-1, 2), points[:1]])


def plan(rig: Any, zero_mm: Sequence[float], config: CollectionConfig, cycle_s: float
         ) -> list[tuple[np.ndarray, int]]:
    """(circle points (n, 2) mm, ticks per sample) per circle, checked against the limits."""
    s, D = rig.robot.length_mm, rig.robot.tendon_radius_mm
    limit = min(rig.safety.tendon_rate_mm_s, rig.drives.max_velocity_mm_s)
    max_step = COLLECT_RATE_FRACTION * limit * cycle_s
    r_ws = rig.safety.workspace_radius_mm
    lo = max(rig.drives.position_min_mm, rig.safety.tendon_min_mm)
    hi = min(rig.drives.position_max_mm, rig.safety.tendon_max_mm)
    counts = six_circle_counts(int(config.total), config.diameters_mm)
    out = []
    for d, n in zip(config.diameters_mm, counts, strict=True):
        if d / 2 > r_ws:
            raise CollectionError(f"circle of {d:g} mm diameter leaves the workspace "
                                  f"(safety.workspace_radius_mm = {r_ws:g})")
        pts = circle(d, n).points
        tps = max(1, round(config.sample_period_s / cycle_s))
        q = module_targets(zero_mm, _dense(pts, tps), s, D)
        if not np.all(np.isfinite(q)) or q.min() < lo or q.max() > hi:
            raise CollectionError(f"circle of {d:g} mm needs module positions outside "
                                  f"[{lo:g}, {hi:g}] mm (drives / safety tendon limits)")
        step = float(np.max(np.abs(np.diff(q, axis=0))))
        if step > max_step:  # slow this circle down to stay inside the rate limit
            tps = math.ceil(tps * step / max_step)
        out.append((pts, tps))
    return out


def collect_six_circles(io: RigIO, rig: Any, zero_mm: Sequence[float],
                        config: CollectionConfig = CollectionConfig(),
                        progress: Callable[[int, int, float], None] | None = None
                        ) -> CollectionResult:
    """Drive the circles from ``zero_mm`` (4,) mm and record them; ends holding the zero.

    ``progress(samples_done, samples_total, robot_s_left)`` is called once per sample.
    """
    zero = np.asarray(zero_mm, float)
    s, D = rig.robot.length_mm, rig.robot.tendon_radius_mm
    circles = plan(rig, zero, config, io.cycle_s)
    total = sum(len(p) for p, _ in circles)
    ticks_left = sum(len(p) * t + 1 for p, t in circles)
    t0 = io.ticks
    done = 0
    records = []
    for g, (pts, tps) in enumerate(circles):
        q = module_targets(zero, _dense(pts, tps), s, D)
        io.move_to(q[0], config.move_speed_mm_s)
        io.clear_frames()  # frames of the hold before the first sample bracket it
        io.hold(SETTLE_S)
        times = np.zeros(len(pts))
        module = np.zeros((len(pts), 4))
        for k in range(len(q)):
            io.tick(q[k])
            ticks_left -= 1
            if k % tps == 0 and k // tps < len(pts):
                j = k // tps
                times[j] = io.clock_s
                module[j] = io.position_mm
                done += 1
                if progress is not None:
                    progress(done, total, ticks_left * io.cycle_s)
        io.hold(SETTLE_S / 3)  # the frames of the last points arrive after the latency
        frames = list(io.frames)
        vis = [f for f in frames if f.visible]
        records.append(CollectionRecord(
            group=g, desired_mm=pts.copy(), sample_times_s=times, module_mm=module,
            frame_numbers=np.array([f.frame_number for f in vis], dtype=np.int64),
            frame_times_s=np.array([f.time_s for f in vis], dtype=float),
            marker_mm=np.array([f.position_mm for f in vis]).reshape(-1, 3),
            marker_quat=np.array([f.quaternion for f in vis]).reshape(-1, 4),
            missing_frames=len(frames) - len(vis)))
    io.move_to(zero, config.move_speed_mm_s)
    return CollectionResult(records, zero, (io.ticks - t0) * io.cycle_s,
                            [t for _, t in circles])


def smooth_track(t_s: np.ndarray, positions_mm: np.ndarray, noise_mm: float,
                 accel_mm_s2: float = SMOOTH_ACCEL_MM_S2) -> np.ndarray:
    """RTS-smoothed positions (m, 3) mm at frame times ``t_s`` (m,) s (increasing), from a
    constant-velocity Kalman filter (filterpy) with measurement noise ``noise_mm`` per axis."""
    from filterpy.kalman import KalmanFilter, rts_smoother

    t = np.asarray(t_s, float)
    z = np.asarray(positions_mm, float)
    if t.ndim != 1 or z.shape != (t.size, 3):
        raise CollectionError(f"smooth_track: times {t.shape} and positions {z.shape} differ")
    if t.size < 2:
        return z.copy()
    if np.any(np.diff(t) <= 0):
        raise CollectionError("smooth_track: frame times must increase")
    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.x = np.concatenate([z[0], (z[1] - z[0]) / (t[1] - t[0])])
    kf.P = np.diag([noise_mm**2] * 3 + [1e4] * 3)
    kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
    kf.R = np.eye(3) * noise_mm**2
    Fs, Qs = [], []
    dts = np.concatenate([[t[1] - t[0]], np.diff(t)])
    for dt in dts:
        F = np.eye(6)
        F[:3, 3:] = np.eye(3) * dt
        # white-noise acceleration, per axis [[dt^4/4, dt^3/2], [dt^3/2, dt^2]] * q^2
        q = np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]]) * accel_mm_s2**2
        Q = np.kron(q, np.eye(3))
        Fs.append(F)
        Qs.append(Q)
    kf.F = Fs[0]
    kf.Q = Qs[0]
    means, covs, _, _ = kf.batch_filter(list(z), Fs=Fs, Qs=Qs)
    xs, _, _, _ = rts_smoother(means, covs, Fs, Qs)
    return np.asarray(xs)[:, :3, 0] if np.asarray(xs).ndim == 3 else np.asarray(xs)[:, :3]


def to_dataset(result: CollectionResult, rig: Any, reg: Registration, cycle_s: float,
               config: CollectionConfig = CollectionConfig()) -> Dataset:
    """The samples of ``result`` (smoothed tips in B, encoders, cable lengths) as a Dataset."""
    s = rig.robot.length_mm
    rate = float(rig.tracker.frame_rate_hz)
    latency = float(rig.tracker.latency_s)
    noise = float(rig.loop.measurement_noise_mm)
    tips, modules, desired, groups = [], [], [], []
    resid_sq, resid_n, dropped = 0.0, 0, 0
    offsets = []
    for rec in result.records:
        if rec.frame_numbers.size < 2:
            raise CollectionError(f"circle {rec.group + 1}: {rec.frame_numbers.size} visible "
                                  "tracker frames; is the tool in view?")
        # host-clock time of each frame: frame number / rate on the tracker's clock, offset by
        # the typical arrival delay: latency, the reply pipeline, and on average half a tick
        # of waiting for the next poll (the 60 Hz frames fall at all phases of the ticks); the
        # median, as a request answered late or early only moves a few frames
        arrival_s = rec.frame_times_s
        fn_s = rec.frame_numbers / rate
        offset = float(np.median(arrival_s - fn_s)) - latency - (REPLY_TICKS + 0.5) * cycle_s
        offsets.append(offset)
        t_frame = fn_s + offset
        raw = reg.tip_in_base(rec.marker_mm, rec.marker_quat)
        sm = smooth_track(t_frame, raw, noise)
        resid_sq += float(np.sum((raw - sm) ** 2))
        resid_n += raw.shape[0]
        t_sample = rec.sample_times_s
        # nearest frame to each sample: refuse to interpolate across a tracking gap
        idx = np.clip(np.searchsorted(t_frame, t_sample), 1, t_frame.size - 1)
        gap = np.minimum(np.abs(t_frame[idx] - t_sample), np.abs(t_frame[idx - 1] - t_sample))
        ok = (gap <= MAX_GAP_FRAMES / rate) & (t_sample >= t_frame[0]) & \
            (t_sample <= t_frame[-1])
        dropped += int(np.sum(~ok))
        tip = np.column_stack([np.interp(t_sample, t_frame, sm[:, a]) for a in range(3)])
        tips.append(tip[ok])
        modules.append(rec.module_mm[ok])
        desired.append(rec.desired_mm[ok])
        groups.append(np.full(int(ok.sum()), rec.group, dtype=np.int64))
    tip = np.vstack(tips)
    module = np.vstack(modules)
    n = tip.shape[0]
    if n == 0:
        raise CollectionError("no sample had a tracker frame near it")
    meta = {"name": "six-circles-rig", "s_mm": s, "D_mm": rig.robot.tendon_radius_mm,
            "counts_per_mm": rig.drives.counts_per_mm, "noise_mm": noise,
            "seed": config.seed, "plant": "rig (tdcr calibrate)", "tracker": "ndi",
            "train_fraction": config.train_fraction,
            "groups": [len(r.desired_mm) for r in result.records],
            "zero_mm": [float(v) for v in result.zero_mm],
            "sample_period_s": config.sample_period_s,
            "smoother": {"kind": "constant-velocity Kalman + RTS (filterpy)",
                         "accel_mm_s2": SMOOTH_ACCEL_MM_S2, "noise_mm": noise},
            "raw_minus_smoothed_rms_mm": math.sqrt(resid_sq / max(1, resid_n)),
            "samples_dropped": dropped,
            "tracker_clock_offset_s": offsets,
            "collection_s": result.duration_s}
    return Dataset(tip, s - (module - result.zero_mm), module, np.vstack(desired),
                   np.concatenate(groups), random_split(n, config.train_fraction,
                                                        config.seed + 1), meta)
