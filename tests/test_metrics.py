"""Tracking metrics on hand-built runs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.kinematics import z_exact
from controller.metrics import (
    MetricsError,
    loop_metrics,
    mean_row,
    trajectory_metrics,
    vdpe_3d,
    vdpe_xy,
)
from controller.trajectories import circle

S = 200.0


def _lifted(xy: np.ndarray) -> np.ndarray:
    return np.column_stack([xy, z_exact(xy[:, 0], xy[:, 1], S)])


def test_constant_offset_gives_mvdpe_3_and_rmvdpe_1_5() -> None:
    d = np.tile(circle().points, (3, 1))
    a = _lifted(d) + np.array([3.0, 0.0, 0.0])
    m = trajectory_metrics(d, a, 100, S)
    assert len(m.loops) == 3
    for lm in (m.overall, m.first, m.last):
        assert lm.mvdpe_mm == pytest.approx(3.0)
        assert lm.rmvdpe_pct == pytest.approx(1.5)
        assert lm.max_vdpe_mm == pytest.approx(3.0)
        assert lm.rmax_vdpe_pct == pytest.approx(1.5)
        assert lm.mvdpe_3d_mm == pytest.approx(3.0)
    assert m.overall.n_points == 300 and m.first.n_points == 100
    assert m.rmvdpe_reduction_pct == pytest.approx(0.0)


def test_xy_error_ignores_z_but_3d_does_not() -> None:
    d = circle().points
    a = _lifted(d) + np.array([0.0, 4.0, 3.0])  # 4 mm in the plane, 5 mm in space
    m = trajectory_metrics(d, a, 100, S)
    assert m.overall.mvdpe_mm == pytest.approx(4.0)
    assert m.overall.mvdpe_3d_mm == pytest.approx(5.0)
    assert m.overall.max_vdpe_3d_mm == pytest.approx(5.0)
    only_z = _lifted(d) + np.array([0.0, 0.0, 7.0])
    m = trajectory_metrics(d, only_z, 100, S)
    assert m.overall.mvdpe_mm == pytest.approx(0.0, abs=1e-12)
    assert m.overall.mvdpe_3d_mm == pytest.approx(7.0)


def test_first_last_loops_max_and_reduction() -> None:
    d = np.tile(circle().points, (3, 1))
    err = np.zeros(300)
    err[:100] = 10.0  # first loop: 10 mm
    err[100:200] = 4.0
    err[200:] = 1.0  # last loop: 1 mm, one 6 mm spike
    err[250] = 6.0
    a = _lifted(d)
    a[:, 0] += err
    m = trajectory_metrics(d, a, 100, S)
    assert m.first.mvdpe_mm == pytest.approx(10.0)
    assert m.first.rmvdpe_pct == pytest.approx(5.0)
    assert m.last.mvdpe_mm == pytest.approx(1.05)
    assert m.last.max_vdpe_mm == pytest.approx(6.0)
    assert m.last.rmax_vdpe_pct == pytest.approx(3.0)
    assert m.loops[1].mvdpe_mm == pytest.approx(4.0)
    assert m.overall.mvdpe_mm == pytest.approx((1000 + 400 + 105) / 300)
    assert m.overall.max_vdpe_mm == pytest.approx(10.0)
    assert m.rmvdpe_reduction_pct == pytest.approx(100 * (5.0 - 0.525) / 5.0)
    row = m.table_row()
    assert row["FMVDPE"] == pytest.approx(10.0)
    assert row["LMaxVDPE"] == pytest.approx(6.0)
    assert row["RMVDPE Reduction"] == pytest.approx(m.rmvdpe_reduction_pct)
    assert row["MVDPE"] == pytest.approx(m.overall.mvdpe_mm)


def test_error_direction_does_not_matter() -> None:
    d = circle().points
    rng = np.random.default_rng(3)
    ang = rng.uniform(0, 2 * np.pi, 100)
    a = _lifted(d)
    a[:, 0] += 2.0 * np.cos(ang)
    a[:, 1] += 2.0 * np.sin(ang)
    np.testing.assert_allclose(vdpe_xy(d, a), 2.0)
    np.testing.assert_allclose(vdpe_xy(d, a[:, :2]), 2.0)


def test_missing_points_are_left_out() -> None:
    d = circle().points
    a = _lifted(d) + np.array([2.0, 0.0, 0.0])
    a[10] = np.nan
    a[20, 1] = np.inf
    m = trajectory_metrics(d, a, 100, S)
    assert m.overall.n_points == 98 and m.overall.n_missing == 2
    assert m.overall.mvdpe_mm == pytest.approx(2.0)
    lm = loop_metrics(np.full(5, np.nan), np.full(5, np.nan), S)
    assert lm.n_points == 0 and lm.n_missing == 5 and math.isnan(lm.mvdpe_mm)


def test_desired_z_given() -> None:
    d = circle().points
    a = np.column_stack([d, np.full(100, 150.0)])
    m = trajectory_metrics(d, a, 100, S, desired_z=148.0)
    assert m.overall.mvdpe_3d_mm == pytest.approx(2.0)
    m = trajectory_metrics(d, a, 100, S, desired_z=np.full(100, 151.0))
    assert m.overall.mvdpe_3d_mm == pytest.approx(1.0)


def test_mean_row_matches_paper_table_2() -> None:
    # Duan et al. 2025, Table 2 (CCMINN): mean row 10.05 / 0.73 / 92.74 % from the three rows
    rows = [{"FRMVDPE": 9.27, "LRMVDPE": 0.57, "RMVDPE Reduction": 93.85},
            {"FRMVDPE": 11.40, "LRMVDPE": 0.94, "RMVDPE Reduction": 91.75},
            {"FRMVDPE": 9.47, "LRMVDPE": 0.69, "RMVDPE Reduction": 92.71}]
    out = mean_row(rows)
    assert out["FRMVDPE"] == pytest.approx(10.05, abs=0.005)
    assert out["LRMVDPE"] == pytest.approx(0.73, abs=0.005)
    assert out["RMVDPE Reduction"] == pytest.approx(92.74, abs=0.05)
    with pytest.raises(MetricsError, match="at least one"):
        mean_row([])
    with pytest.raises(MetricsError, match="different columns"):
        mean_row([{"a": 1.0}, {"b": 2.0}])


def test_bad_inputs_refused() -> None:
    d = circle().points
    a = _lifted(d)
    with pytest.raises(MetricsError, match=r"desired must have shape \(N, 2\)"):
        trajectory_metrics(a, a, 100, S)
    with pytest.raises(MetricsError, match=r"actual must have shape \(N, 3\)"):
        trajectory_metrics(d, d, 100, S)
    with pytest.raises(MetricsError, match="actual has 99"):
        trajectory_metrics(d, a[:99], 100, S)
    with pytest.raises(MetricsError, match="whole number"):
        trajectory_metrics(d[:90], a[:90], 100, S)
    with pytest.raises(MetricsError, match="points_per_loop"):
        trajectory_metrics(d, a, 0, S)
    with pytest.raises(MetricsError, match="length_mm"):
        trajectory_metrics(d, a, 100, -1.0)
    with pytest.raises(MetricsError, match="reach"):
        trajectory_metrics(3 * d, a, 100, S)
    bad = d.copy()
    bad[0, 0] = np.nan
    with pytest.raises(MetricsError, match="desired points must be finite"):
        trajectory_metrics(bad, a, 100, S)
    with pytest.raises(MetricsError, match="actual has"):
        vdpe_xy(d, a[:5])
    with pytest.raises(MetricsError, match="desired_xyz"):
        vdpe_3d(d, a)
