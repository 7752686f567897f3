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
)


def _sweep(taut: float, *, slope: float = 20.5, no_load: float = 20.0, noise: float = 0.0,
           start: float = -0.35, stop: float = 0.75, step: float = FINE_STEP_MM,
           seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Positions and whole-mA currents of a tendon going taut at ``taut`` mm."""
    rng = np.random.default_rng(seed)
    q = taut + np.arange(start, stop, step)
    i = no_load + slope * np.maximum(q - taut, 0.0) + rng.normal(0.0, noise, q.size)
    return q, np.round(i)


@pytest.mark.parametrize("taut", [-0.3, 0.0, 0.8, 1.2])
def test_quantised_current_gives_the_taut_point_to_a_hundredth_of_a_mm(taut):
    q, i = _sweep(taut)
    fit = fit_taut_point(q, i, tendon=2)
    assert abs(fit.taut_mm - taut) < 0.01
    assert fit.slope_ma_per_mm == pytest.approx(20.5, rel=0.03)
    assert fit.no_load_ma == 20.0
    assert fit.points >= 10


def test_noisy_current_still_within_the_goal():
    # the drives report an averaged current; a third of a mA of noise on top of the quantum
    errs = [fit_taut_point(*_sweep(0.5, noise=0.3, seed=s)).taut_mm - 0.5 for s in range(10)]
    assert np.max(np.abs(errs)) < 0.05


def test_tendon_already_taut_at_the_start_is_named():
    for start, step in ((0.05, FINE_STEP_MM), (-0.4, 0.25), (0.1, 0.25)):
        q, i = _sweep(0.0, start=start, step=step, stop=3.0)
        with pytest.raises(ZeroingError, match=r"tendon 3: .*taut there.*release"):
            fit_taut_point(q, i, tendon=3)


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
