"""A lab's path from a file (controller/path_file.py): the shipped examples load, a timed file
keeps its timing, and every bad file is refused in one line naming its line and column."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from controller.path_file import PathFileError, is_path_file, load_path
from controller.rig_config import load_rig
from controller.trajectories import Trajectory, TrajectoryError, circle, summary_trajectory

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def rig():
    return load_rig()


def _write(tmp_path, name: str, text: str):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_the_shipped_examples_load_as_closed_loops(rig):
    liss = load_path(ROOT / "examples" / "lissajous.csv", rig)
    assert liss.name == "lissajous" and liss.n_points == 100 and liss.loop_period_s == 20.0
    steps = np.linalg.norm(np.diff(np.vstack([liss.points, liss.points[:1]]), axis=0), axis=1)
    # constant tip speed: equal arc steps (the chords only shorten at the sharpest turns)
    assert steps.std() / steps.mean() < 0.03 and steps.max() / steps.min() < 1.15
    spiral = load_path(ROOT / "examples" / "spiral.csv", rig)
    assert spiral.loop_period_s == 32.0  # the file's own timing: its last row's t_s
    r = np.hypot(spiral.points[:, 0], spiral.points[:, 1])
    assert r.min() == pytest.approx(15.0, abs=0.1) and r.max() == pytest.approx(60.0, abs=0.1)
    # constant angular speed as written: steps grow with the radius
    steps = np.linalg.norm(np.diff(spiral.points, axis=0), axis=1)
    assert steps[45:55].mean() > 3.0 * steps[:5].mean()
    assert is_path_file("my.CSV") and is_path_file("p.json") and not is_path_file("circle")


def test_a_closed_circle_written_out_is_the_builtin_one(rig, tmp_path):
    th = np.linspace(0.0, 2 * math.pi, 721)  # closed: the last row repeats the first
    rows = "\n".join(f"{60 * math.cos(a):.9f},{60 * math.sin(a):.9f}" for a in th)
    got = load_path(_write(tmp_path, "c.csv", "x_mm,y_mm\n" + rows + "\n"), rig)
    np.testing.assert_allclose(got.points, circle(120.0).points, atol=0.02)


def test_json_points_and_the_summary_round_trip(rig, tmp_path):
    pts = [[40.0, 0.0], [0.0, 40.0], [-40.0, 0.0], [0.0, -40.0]]
    p = _write(tmp_path, "sq.json", json.dumps({"points": pts, "closed": True}))
    traj = load_path(p, rig, loop_period_s=30.0)
    assert traj.loop_period_s == 30.0 and traj.n_points == 100
    summary = {"trajectory": traj.name, "trajectory_points": traj.points.tolist(),
               "loop_period_s": traj.loop_period_s, "points_per_loop": traj.n_points}
    again = summary_trajectory(summary)
    assert isinstance(again, Trajectory) and np.array_equal(again.points, traj.points)


@pytest.mark.parametrize("name, text, message", [
    ("a.csv", "x_mm,y_mm\n1,2\n3,oops\n5,6\n", r"a\.csv: line 3, column 2 \(y_mm\): 'oops' is "
     "not a number"),
    ("b.csv", "# a path\nx_mm,y_mm\n1,2\n3\n5,6\n", r"line 4, column 2: 1 value\(s\), the "
     "header has 2"),
    ("c.csv", "x_mm,q_mm\n1,2\n", r"line 1, column 2: unknown column 'q_mm'"),
    ("d.csv", "t_s,x_mm,y_mm\n0,1,1\n1,2,2\n0.5,3,3\n", r"line 4, column 1 \(t_s\): t_s = 0.5 "
     "is not after"),
    ("e.csv", "x_mm,y_mm\n0,0\n200,0\n0,10\n", r"line 3: point \(200, 0\) mm is 200.0 mm from "
     r"the robot's axis, outside safety.workspace_radius_mm = 130"),
    ("f.csv", "# path: open\nx_mm,y_mm\n0,0\n", r"f\.csv: 1 point\(s\); an open path needs "
     "at least 2"),
    ("g.json", '{"points": [[1, 2], [3, 4],\n  [5, ]]}', r"g\.json: line 2, column 7: not JSON"),
    ("h.json", '{"points": [[1, 2], [3, "x"], [5, 6]]}', r"point 1: expected \[x_mm, y_mm\]"),
    ("i.csv", "x_mm,y_mm\n", r"0 point\(s\)"),
])
def test_a_bad_file_is_refused_naming_line_and_column(rig, tmp_path, name, text, message):
    with pytest.raises(PathFileError, match=message) as info:
        load_path(_write(tmp_path, name, text), rig)
    assert "\n" not in str(info.value)  # one line


def test_a_path_too_fast_for_the_tendons_is_refused_with_its_line(rig, tmp_path):
    th = np.linspace(0.0, 2 * math.pi, 37)[:-1]
    rows = "\n".join(f"{100 * math.cos(a):.3f},{100 * math.sin(a):.3f}" for a in th)
    p = _write(tmp_path, "fast.csv", "x_mm,y_mm\n" + rows + "\n")
    with pytest.raises(PathFileError, match=r"fast\.csv: line \d+: the tendons would move at "
                       r"[0-9.]+ mm/s there, above safety.tendon_rate_mm_s = 15"):
        load_path(p, rig, loop_period_s=2.0)
    assert load_path(p, rig, loop_period_s=30.0).loop_period_s == 30.0


def test_an_open_path_is_resampled_once_at_constant_speed_and_holds_its_end(rig, tmp_path):
    from controller.path_file import OPEN_SAMPLE_PERIOD_S, OPEN_SPEED_MM_S

    raster = load_path(ROOT / "examples" / "raster.csv", rig)
    assert not raster.closed and raster.name == "raster"
    assert raster.sample_period_s == pytest.approx(OPEN_SAMPLE_PERIOD_S, rel=1e-3)
    steps = np.linalg.norm(np.diff(raster.points, axis=0), axis=1)
    # constant tip speed along the polyline: the chords only shorten in the half-circle turns
    assert np.median(steps) == pytest.approx(OPEN_SPEED_MM_S * raster.sample_period_s, rel=1e-3)
    assert raster.duration_s == pytest.approx(raster.perimeter_mm / OPEN_SPEED_MM_S, rel=0.01)
    rows = np.loadtxt(ROOT / "examples" / "raster.csv", delimiter=",", comments="#",
                      skiprows=6)
    np.testing.assert_allclose(raster.points[0], rows[0], atol=1e-9)  # no closing step back:
    np.testing.assert_allclose(raster.points[-1], rows[-1], atol=1e-9)  # first row to last
    # after its last point the desired point stays there; a point beyond it does not exist
    np.testing.assert_allclose(raster.position_at(raster.duration_s + 5.0), rows[-1])
    with pytest.raises(TrajectoryError, match="open path"):
        raster.point(raster.n_points)
    # timed: its own clock, a point every 0.2 s from the first row's time to the last's
    timed = _write(tmp_path, "t.csv", "# path: open\nt_s,x_mm,y_mm\n0,-30,0\n3,0,0\n9,30,0\n")
    t = load_path(timed, rig)
    assert t.n_points == 46 and t.duration_s == pytest.approx(9.0)
    assert t.position_at(3.0)[0] == pytest.approx(0.0) and t.position_at(6.0)[0] == \
        pytest.approx(15.0)
    with pytest.raises(PathFileError, match="an open path has no loop period"):
        load_path(timed, rig, loop_period_s=10.0)
    summary = {"trajectory": t.name, "trajectory_points": t.points.tolist(),
               "loop_period_s": t.loop_period_s, "trajectory_closed": False}
    again = summary_trajectory(summary)
    assert not again.closed and np.array_equal(again.points, t.points)

