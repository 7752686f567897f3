"""The tracker latency from the registration sweep, on synthetic sweeps with a known latency."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from calibration.latency import (
    LatencyError,
    SweepMotion,
    estimate_latency,
    measured_latency_s,
    with_measured_latency,
)
from calibration.registration import PoseObservation, Registration
from controller.rig_config import load_rig

RATE_HZ, CYCLE_S = 60.0, 0.001
ZERO = np.array([1.0, 2.0, 1.5, 0.5])
THETA_D = 9.6  # bend x tendon radius (mm): the pattern's amplitude
R_MM, Z_MM = 95.0, 160.0
OMEGA = 1.25  # rad/s, the sweep's turning rate
LAG = math.radians(2.0)  # friction's lag of a sweep


def _offset(phi: np.ndarray, sweep: int) -> np.ndarray:
    """The tip's azimuth offset from the pattern's direction: friction's lag and a built robot's
    own asymmetry (first and second harmonic)."""
    return sweep * LAG + 0.03 * np.cos(phi - 0.4) + 0.02 * np.sin(2 * phi)


def _registration() -> Registration:
    return Registration(rotation_tb=(1.0, 0.0, 0.0, 0.0), translation_tb_mm=(0.0, 0.0, 0.0),
                        marker_offset_mm=(0.0, 0.0, 0.0), marker_rotation=(1.0, 0.0, 0.0, 0.0),
                        marker_axial_given=True, residual_rms_mm=0.0, residual_max_mm=0.0,
                        residuals_mm=(), rejected_poses=(), frames_used=0, frames_dropped=0)


def _tip(az: np.ndarray) -> np.ndarray:
    return np.column_stack([R_MM * np.cos(az), R_MM * np.sin(az), np.full(az.shape, Z_MM)])


def _sweep(latency_s: float, noise_mm: float = 0.1, seed: int = 1, stall_s: float = 0.0
           ) -> tuple[list[SweepMotion], list[PoseObservation]]:
    """Eight 45-degree moves each way with holds between, frames dated by ``latency_s``.

    ``stall_s``: the host stalls that long halfway through every move, as a loaded real-time
    machine does; its ticks are not caught up, so the pattern pauses on the wall clock and the
    tick count falls behind it."""
    rng = np.random.default_rng(seed)
    holds, motions = [], []
    t_end = 0.0
    for sweep in (1, -1):
        phi = 0.0
        for _ in range(8):
            n = round(math.pi / 4 / OMEGA / CYCLE_S)
            t = t_end + CYCLE_S * (1 + np.arange(n)) + stall_s * (np.arange(n) >= n // 2)
            enc = phi + sweep * OMEGA * CYCLE_S * np.arange(n)  # the pattern moves per tick
            q = np.column_stack([np.cos(enc), np.sin(enc), -np.cos(enc), -np.sin(enc)])
            modules = ZERO + THETA_D * q
            # frames exposed while the segment moves (the tip where its last tick put it),
            # arriving latency + up to 3 ms later, read at the next tick
            k = np.arange(math.ceil(t[0] * RATE_HZ), math.floor(t[-1] * RATE_HZ) + 1)
            e = k / RATE_HZ
            pe = enc[np.searchsorted(t, e, side="right") - 1]
            arrive = e + latency_s + rng.uniform(0, 0.003, e.size)
            read = t[np.minimum(np.searchsorted(t, arrive), n - 1)]
            keep = arrive <= t[-1]
            pos = _tip(pe + _offset(pe, sweep)) + rng.normal(0, noise_mm, (e.size, 3))
            quat = np.tile([1.0, 0.0, 0.0, 0.0], (e.size, 1))
            motions.append(SweepMotion(sweep, t, modules, read[keep], k[keep].astype(float),
                                       pos[keep], quat[keep]))
            phi += sweep * math.pi / 4
            t_end = float(t[-1]) + 0.4
            hold = _tip(np.array([phi + _offset(np.array([phi]), sweep)[0]]))
            holds.append(PoseObservation("circle", np.repeat(hold, 20, axis=0)
                                         + rng.normal(0, noise_mm, (20, 3)),
                                         np.tile([1.0, 0.0, 0.0, 0.0], (20, 1)),
                                         phi_rad=phi % (2 * math.pi), sweep=sweep))
    return motions, holds


@pytest.mark.parametrize("latency_s", [0.012, 0.027])
def test_the_latency_comes_back_within_a_millisecond(latency_s):
    motions, holds = _sweep(latency_s)
    est = estimate_latency(motions, holds, _registration(), ZERO, RATE_HZ)
    # the filter's latency: the shortest arrival, i.e. latency + the tick's rounding (< 1 ms)
    assert latency_s - 0.001 < est.latency_s < latency_s + 0.002, est
    assert est.frames_used > 100
    assert est.rate_rad_s == pytest.approx(OMEGA, rel=0.01)


def test_a_real_time_stall_does_not_bias_the_latency():
    """A loaded host stalls 40 ms in every move; dated by the host's clock the latency holds,
    dated by tick count (which a stall leaves behind) it would come out short."""
    motions, holds = _sweep(0.015, stall_s=0.04)
    est = estimate_latency(motions, holds, _registration(), ZERO, RATE_HZ)
    assert 0.014 < est.latency_s < 0.017, est
    # the same sweep dated by tick count: every stall so far left behind
    by_ticks = []
    for j, m in enumerate(motions):
        n = m.times_s.size
        behind = 0.04 * (j + (np.arange(n) >= n // 2))
        at = np.searchsorted(m.times_s, m.frame_times_s)
        by_ticks.append(dataclasses.replace(m, times_s=m.times_s - behind,
                                            frame_times_s=m.frame_times_s - behind[at]))
    assert abs(estimate_latency(by_ticks, holds, _registration(), ZERO, RATE_HZ).latency_s
               - 0.015) > 0.003


def test_a_sweep_without_frames_is_refused_by_name():
    motions, holds = _sweep(0.02)
    empty = [dataclasses.replace(m, frame_times_s=m.frame_times_s[:0],
                                 frame_numbers=m.frame_numbers[:0],
                                 positions_mm=m.positions_mm[:0], quaternions=m.quaternions[:0])
             for m in motions]
    with pytest.raises(LatencyError, match="no tracker frame arrived"):
        estimate_latency(empty, holds, _registration(), ZERO, RATE_HZ)


def test_the_run_uses_the_measured_latency_unless_told_not_to():
    rig = load_rig()
    reg = _registration()
    measured = dataclasses.replace(reg, extra={"tracker_latency": {"latency_s": 0.031}})
    assert measured_latency_s(reg) is None
    out, note = with_measured_latency(rig, measured)
    assert out.tracker.latency_s == pytest.approx(0.031) and "measured" in note
    off = dataclasses.replace(rig, calibration=dataclasses.replace(
        rig.calibration, use_measured_latency=False))
    out, note = with_measured_latency(off, measured)
    assert out.tracker.latency_s == rig.tracker.latency_s and "use_measured_latency" in note
    failed = dataclasses.replace(reg, extra={"tracker_latency": {"error": "no frames"}})
    out, note = with_measured_latency(rig, failed)
    assert out.tracker.latency_s == rig.tracker.latency_s and "no frames" in note
