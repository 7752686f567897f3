"""Desired trajectories: shapes, sizes, point counts, spacing, timing and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.trajectories import (
    TRAJECTORY_NAMES,
    Trajectory,
    TrajectoryError,
    circle,
    data_collection_circles,
    figure_eight,
    make_trajectory,
    rectangle,
    triangle,
    workspace_ok,
)


def _steps(traj: Trajectory) -> np.ndarray:
    """Distances between consecutive points, the closing step included (mm)."""
    closed = np.vstack([traj.points, traj.points[:1]])
    return np.linalg.norm(np.diff(closed, axis=0), axis=1)


def _contains(points: np.ndarray, p: tuple[float, float], tol: float = 1e-9) -> bool:
    return bool(np.any(np.linalg.norm(points - np.asarray(p), axis=1) < tol))


def test_default_point_counts() -> None:
    for traj in (circle(), rectangle(), triangle(), figure_eight()):
        assert traj.points.shape == (100, 2), traj.name
        assert traj.n_points == 100


def test_circle_diameter_centre_and_spacing() -> None:
    c = circle()
    r = np.hypot(c.points[:, 0], c.points[:, 1])
    np.testing.assert_allclose(r, 60.0, atol=1e-9)
    np.testing.assert_allclose(c.points.mean(axis=0), 0.0, atol=1e-9)
    np.testing.assert_allclose(c.points[0], [60.0, 0.0], atol=1e-12)
    steps = _steps(c)
    np.testing.assert_allclose(steps, 120.0 * math.sin(math.pi / 100), rtol=1e-9)
    # counter-clockwise: the second point has positive y
    assert c.points[1, 1] > 0


def test_rectangle_size_corners_on_sides() -> None:
    r = rectangle()
    x, y = r.points[:, 0], r.points[:, 1]
    assert x.max() - x.min() == pytest.approx(140.0)
    assert y.max() - y.min() == pytest.approx(100.0)
    assert (x.max() + x.min(), y.max() + y.min()) == pytest.approx((0.0, 0.0))
    for corner in ((70, -50), (70, 50), (-70, 50), (-70, -50)):
        assert _contains(r.points, corner), corner
    on_side = np.isclose(np.abs(x), 70.0) | np.isclose(np.abs(y), 50.0)
    assert on_side.all()
    steps = _steps(r)
    assert steps.max() / steps.min() < 1.02
    assert steps.sum() == pytest.approx(480.0)


def test_triangle_equilateral_centred() -> None:
    t = triangle()
    rc = 140.0 / math.sqrt(3.0)
    corners = rc * np.array([[math.cos(a), math.sin(a)]
                             for a in np.deg2rad([90.0, 210.0, 330.0])])
    for corner in corners:
        assert _contains(t.points, tuple(corner)), corner
    np.testing.assert_allclose(corners.mean(axis=0), 0.0, atol=1e-9)  # centroid on the axis
    np.testing.assert_allclose(np.linalg.norm(corners - np.roll(corners, 1, axis=0), axis=1),
                               140.0)
    np.testing.assert_allclose(t.points[0], corners[0], atol=1e-12)
    # every point on one of the three sides: distance from the centroid to the side line = rc/2
    normals = -corners / rc  # outward unit normal of the side opposite each corner
    dist = t.points @ normals.T  # signed distance along each side's outward normal
    assert np.all(np.isclose(dist, rc / 2.0, atol=1e-9).any(axis=1))
    assert np.all(dist <= rc / 2.0 + 1e-9)
    steps = _steps(t)
    assert steps.max() / steps.min() < 1.04
    assert steps.sum() == pytest.approx(420.0)


def test_figure_eight_shape_and_spacing() -> None:
    f = figure_eight()
    np.testing.assert_allclose(f.points[0], [0.0, 0.0], atol=1e-9)
    assert f.points[:, 0].max() == pytest.approx(60.0, abs=0.05)
    assert f.points[:, 0].min() == pytest.approx(-60.0, abs=0.05)
    assert f.points[:, 1].max() == pytest.approx(30.0, abs=0.2)
    np.testing.assert_allclose(f.points.mean(axis=0), 0.0, atol=1e-6)
    # crosses the axis twice per loop (start and half way): two lobes on either side of x = 0
    assert np.sum(f.points[:, 0] > 0) == pytest.approx(49, abs=1)
    assert np.sum(f.points[:, 0] < 0) == pytest.approx(49, abs=1)
    steps = _steps(f)
    assert steps.max() / steps.min() < 1.01


def test_six_data_collection_circles() -> None:
    circles = data_collection_circles()
    assert len(circles) == 6
    diameters = [2 * np.hypot(*c.points[0]) for c in circles]
    np.testing.assert_allclose(diameters, [36, 72, 108, 144, 180, 216])
    assert all(c.n_points == 100 for c in circles)


@pytest.mark.parametrize("n", [3, 4, 7, 100, 257])
def test_point_count_honoured(n: int) -> None:
    for make in (circle, triangle, figure_eight):
        assert make(n_points=n).n_points == n
    if n >= 4:
        r = rectangle(n_points=n)
        assert r.n_points == n
        for corner in ((70, -50), (70, 50), (-70, 50), (-70, -50)):
            assert _contains(r.points, corner)


def test_custom_sizes_scale() -> None:
    assert np.hypot(*circle(50.0).points[3]) == pytest.approx(25.0)
    r = rectangle(60.0, 20.0)
    assert np.ptp(r.points[:, 0]) == pytest.approx(60.0)
    assert np.ptp(r.points[:, 1]) == pytest.approx(20.0)
    assert _steps(triangle(30.0)).sum() == pytest.approx(90.0)


@pytest.mark.parametrize("bad", [0.0, -10.0, float("nan"), float("inf"), "wide", None])
def test_bad_sizes_refused(bad: object) -> None:
    with pytest.raises(TrajectoryError, match="diameter_mm"):
        circle(bad)  # type: ignore[arg-type]
    with pytest.raises(TrajectoryError, match="height_mm"):
        rectangle(140.0, bad)  # type: ignore[arg-type]
    with pytest.raises(TrajectoryError, match="side_mm"):
        triangle(bad)  # type: ignore[arg-type]
    with pytest.raises(TrajectoryError, match="width_mm"):
        figure_eight(bad)  # type: ignore[arg-type]
    with pytest.raises(TrajectoryError, match="loop_period_s"):
        circle(120.0, 100, bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", [2, 0, -5, 3.5, True, "100"])
def test_bad_point_counts_refused(bad: object) -> None:
    with pytest.raises(TrajectoryError, match="n_points"):
        circle(n_points=bad)  # type: ignore[arg-type]


def test_rectangle_needs_four_points() -> None:
    with pytest.raises(TrajectoryError, match=r"n_points = 3: .* 4 corners"):
        rectangle(n_points=3)


def test_make_trajectory_by_name() -> None:
    assert set(TRAJECTORY_NAMES) == {"circle", "rectangle", "triangle", "figure-eight"}
    for name in TRAJECTORY_NAMES:
        assert make_trajectory(name).name == name
    assert make_trajectory("Figure_Eight").name == "figure-eight"
    assert make_trajectory("figure8").name == "figure-eight"
    c = make_trajectory("circle", n_points=50, diameter_mm=80.0, loop_period_s=10.0)
    assert c.n_points == 50 and c.loop_period_s == 10.0
    assert np.hypot(*c.points[0]) == pytest.approx(40.0)
    with pytest.raises(TrajectoryError, match="unknown trajectory 'spiral'"):
        make_trajectory("spiral")
    with pytest.raises(TrajectoryError, match="no parameter 'diameter_mm'"):
        make_trajectory("rectangle", diameter_mm=10.0)
    with pytest.raises(TrajectoryError, match="must be a string"):
        make_trajectory(None)  # type: ignore[arg-type]


def test_timing_and_indexing() -> None:
    c = circle(loop_period_s=20.0)
    assert c.sample_period_s == pytest.approx(0.2)
    assert c.index_at(0.0) == 0
    assert c.index_at(0.2) == 1
    assert c.index_at(20.1) == 100
    np.testing.assert_array_equal(c.point(100), c.points[0])
    np.testing.assert_array_equal(c.point(257), c.points[57])
    np.testing.assert_allclose(c.position_at(0.2 * 57), c.points[57], atol=1e-12)
    mid = c.position_at(0.2 * 99.5)  # half way along the closing step
    np.testing.assert_allclose(mid, 0.5 * (c.points[99] + c.points[0]), atol=1e-12)
    out = np.empty(2)
    assert c.position_at(3.3, out=out) is out
    assert c.loop(5) is c.points
    for call in (lambda: c.index_at(-1.0), lambda: c.position_at(-0.1), lambda: c.point(-1),
                 lambda: c.loop(-1)):
        with pytest.raises(TrajectoryError, match=">= 0"):
            call()


def test_points_read_only_and_copied() -> None:
    src = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    t = Trajectory("mine", src)
    src[0, 0] = 99.0
    assert t.points[0, 0] == 1.0
    with pytest.raises(ValueError):
        t.points[0, 0] = 5.0
    assert t.perimeter_mm == pytest.approx(2 + 2 * math.sqrt(2))
    with pytest.raises(TrajectoryError, match="shape"):
        Trajectory("bad", np.zeros((2, 2)))
    with pytest.raises(TrajectoryError, match="finite"):
        Trajectory("bad", np.array([[0.0, 0.0], [1.0, np.nan], [0.0, 1.0]]))


def test_workspace_ok() -> None:
    c = circle(120.0)
    assert c.max_radius_mm() == pytest.approx(60.0)
    assert workspace_ok(c.points, 60.0 + 1e-9)
    assert not workspace_ok(c.points, 59.0)
    assert not workspace_ok(np.array([[0.0, np.nan]]), 100.0)
    with pytest.raises(TrajectoryError, match="shape"):
        workspace_ok(np.zeros(4), 10.0)
    with pytest.raises(TrajectoryError, match="max_radius_mm"):
        workspace_ok(c.points, -1.0)


def test_summary_trajectory_keeps_the_runs_size_and_period() -> None:
    from controller.trajectories import summary_trajectory

    old = {"trajectory": "circle", "points_per_loop": 50, "loop_period_s": 10.0}
    t = summary_trajectory(old)  # a summary from before sizes were recorded: the default
    assert t.n_points == 50 and t.loop_period_s == 10.0
    assert abs(t.max_radius_mm() - 60.0) < 1e-9
    sized = summary_trajectory({**old, "trajectory_size": {"diameter_mm": 90.0}})
    assert abs(sized.max_radius_mm() - 45.0) < 1e-9
    rect = summary_trajectory({"trajectory": "rectangle", "points_per_loop": 100,
                               "loop_period_s": 20.0,
                               "trajectory_size": {"width_mm": 70.0, "height_mm": 50.0}})
    assert np.allclose(np.abs(rect.points).max(axis=0), [35.0, 25.0])


def test_an_open_trajectory_runs_once_and_its_normals_take_one_neighbour_at_the_ends():
    from controller.learning.excitation import path_normals

    pts = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [20.0, 10.0]])
    t = Trajectory("l", pts, loop_period_s=4.0, closed=False)
    assert t.duration_s == pytest.approx(3.0) and t.perimeter_mm == pytest.approx(30.0)
    np.testing.assert_allclose(t.position_at(2.5), [20.0, 5.0])
    np.testing.assert_allclose(t.position_at(3.0), [20.0, 10.0])
    np.testing.assert_allclose(t.position_at(7.9), [20.0, 10.0])  # held, not back to the start
    closed = Trajectory("c", pts, loop_period_s=4.0)
    np.testing.assert_allclose(closed.position_at(3.5), [10.0, 5.0])  # on its way back
    n = path_normals(pts, closed=False)
    np.testing.assert_allclose(n[0], [0.0, 1.0])  # the first step's normal, not the wrap's
    np.testing.assert_allclose(n[-1], [-1.0, 0.0])
    assert not np.allclose(path_normals(pts)[0], [0.0, 1.0])
