"""Taut-point fit of a reel-in sweep (synthetic current curves) and the zeroing result."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibration.zeroing import (
    FINE_STEP_MM,
    ZeroingError,
    ZeroingResult,
    fit_taut_point,
    zero_tendons,
)
from firmware_bridge.pdo_frames import CURRENT_EVERY_N_SYNC


def _sweep(taut: float, *, slope: float = 20.5, no_load: float = 20.0, noise: float = 0.0,
           start: float = -0.35, stop: float = 0.75, step: float = FINE_STEP_MM,
           seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Positions and whole-mA currents of a tendon going taut at ``taut`` mm."""
    rng = np.random.default_rng(seed)
    q = taut + np.arange(start, stop, step)
    i = no_load + slope * np.maximum(q - taut, 0.0) + rng.normal(0.0, noise, q.size)
    return q, np.round(i)


@pytest.mark.learned
@pytest.mark.parametrize("taut", [-0.3, 0.0, 0.8, 1.2])
def test_quantised_current_gives_the_taut_point_to_a_hundredth_of_a_mm(taut):
    q, i = _sweep(taut)
    fit = fit_taut_point(q, i, tendon=2)
    assert abs(fit.taut_mm - taut) < 0.01
    assert fit.slope_ma_per_mm == pytest.approx(20.5, rel=0.03)
    assert fit.no_load_ma == 20.0
    assert fit.points >= 10


@pytest.mark.learned
def test_noisy_current_still_within_the_goal():
    # the drives report an averaged current; a third of a mA of noise on top of the quantum
    errs = [fit_taut_point(*_sweep(0.5, noise=0.3, seed=s)).taut_mm - 0.5 for s in range(10)]
    assert np.max(np.abs(errs)) < 0.05


def test_tendon_already_taut_at_the_start_is_named():
    for start, step in ((0.05, FINE_STEP_MM), (-0.4, 0.25), (0.1, 0.25)):
        q, i = _sweep(0.0, start=start, step=step, stop=3.0)
        with pytest.raises(ZeroingError, match=r"tendon 3: .*taut there.*release"):
            fit_taut_point(q, i, tendon=3)
    # a sweep that rose at once and stopped after a few points
    with pytest.raises(ZeroingError, match=r"tendon 2: the current rose 15 mA within the first "
                                           r"5 points.*taut at the start.*load off the tip"):
        fit_taut_point([0.0, 0.25, 0.5, 0.75, 1.0], [20, 24, 28, 31, 35], tendon=2)


def test_current_that_never_rises_is_named():
    q = np.arange(0.0, 3.0, 0.1)
    with pytest.raises(ZeroingError, match=r"tendon 1: the current never rose.*attached"):
        fit_taut_point(q, np.full(q.size, 20.0), tendon=1)


def test_too_few_points_above_the_noise_and_bad_input_are_refused():
    q, i = _sweep(0.0, stop=0.2)
    with pytest.raises(ZeroingError, match="points above the noise"):
        fit_taut_point(q, i, tendon=4)
    with pytest.raises(ZeroingError, match="must increase"):
        fit_taut_point(q[::-1], i[::-1])
    with pytest.raises(ZeroingError, match="equal-length"):
        fit_taut_point(q, i[:-1])
    with pytest.raises(ZeroingError, match="non-finite"):
        fit_taut_point(np.append(q, np.nan), np.append(i, 1.0))


def test_result_round_trips_through_json():
    res = ZeroingResult(taut_mm=(0.8, -0.3, 0.5, 1.2), zero_mm=(1.0, -0.1, 0.7, 1.4),
                        pretension_mm=0.2, slope_ma_per_mm=(20.0,) * 4, no_load_ma=(20.0,) * 4,
                        fit_rms_ma=(0.3,) * 4, fit_points=(20, 19, 20, 20),
                        coarse_taut_mm=(0.9, -0.2, 0.5, 1.3),
                        current_at_zero_ma=(34.0, 35.0, 31.0, 31.0), duration_s=15.0)
    back = ZeroingResult.from_dict(json.loads(json.dumps(res.to_dict())))
    assert back == res
    data = res.to_dict()
    data["zero_mm"] = [1.0, 2.0]
    with pytest.raises(ValueError, match="zero_mm must be 4 values"):
        ZeroingResult.from_dict(data)
    with pytest.raises(ValueError, match="taut_mm"):
        ZeroingResult.from_dict({k: v for k, v in res.to_dict().items() if k != "taut_mm"})


class _Drives:
    node_ids = (1, 2, 3, 4)

    def __init__(self) -> None:
        self.current_age = [0] * 4


class _TendonRig:
    """Stand-in for RigIO: modules approach their targets with a lag (half the gap per tick),
    the current (whole mA) comes every CURRENT_EVERY_N_SYNC ticks at phase ``phase``. With
    ``late_coarse`` a tendon reeled in by coarse steps reads taut 0.5 mm late (friction), more
    than the fine sweep's head start."""

    cycle_s = 0.004
    position_max_mm = 30.0

    def __init__(self, taut, phase: int, late_coarse: bool = False) -> None:
        self.taut = np.asarray(taut, float)
        self.phase = phase
        self.drives = _Drives()
        self.ticks = 0
        self.q = np.zeros(4)
        self.target = np.zeros(4)
        self._current = np.full(4, 20.0)
        self.late = np.zeros(4)
        self.late_coarse = late_coarse

    def tick(self, targets=None) -> None:
        if targets is not None:
            t = np.asarray(targets, float)
            step = t - self.target
            if self.late_coarse:
                self.late[(step > 0.2) & (step < 0.3)] = 0.5
                self.late[(step > 0.0) & (step < 0.1)] = 0.0
            self.target = t.copy()
        self.q += 0.5 * (self.target - self.q)
        self.ticks += 1
        self.drives.current_age = [a + 1 for a in self.drives.current_age]
        if self.ticks % CURRENT_EVERY_N_SYNC == self.phase:
            taut = self.taut + self.late
            self._current = np.round(20.0 + 20.5 * np.maximum(self.q - taut, 0.0))
            self.drives.current_age = [0] * 4

    @property
    def position_mm(self) -> np.ndarray:
        return self.q.copy()

    @property
    def current_ma(self) -> np.ndarray:
        return self._current.copy()

    def move_to(self, targets, speed_mm_s=None) -> None:
        for _ in range(20):
            self.tick(targets)

    def hold(self, seconds: float) -> None:
        for _ in range(round(seconds / self.cycle_s)):
            self.tick(None)


TAUT = (0.6, 1.0, -0.4, 0.3)


def test_zeroing_does_not_depend_on_the_phase_of_the_current_tpdo():
    """Each point's current is sampled the same time after its step, whatever the phase."""
    results = [zero_tendons(_TendonRig(TAUT, phase)).taut_mm
               for phase in range(CURRENT_EVERY_N_SYNC)]
    assert all(r == results[0] for r in results), results
    assert np.max(np.abs(np.asarray(results[0]) - TAUT)) < 0.02


def test_a_fine_sweep_that_starts_taut_is_repeated_from_further_back(caplog):
    rig = _TendonRig(TAUT, 3, late_coarse=True)
    res = zero_tendons(rig)
    assert np.max(np.abs(np.asarray(res.coarse_taut_mm) - TAUT)) > 0.4  # the coarse was late
    assert np.max(np.abs(np.asarray(res.taut_mm) - TAUT)) < 0.02
    assert "repeating the fine sweep" in caplog.text
