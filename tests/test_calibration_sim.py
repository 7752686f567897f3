"""Pre-flight, tendon zeroing and registration on ``tdcr sim`` in lockstep (separate process,
cross-process CAN bus, tracker on a pty), against the simulator's hidden ground truth."""

from __future__ import annotations

import contextlib
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibration.pose_sweep import register
from calibration.preflight import check_tracker, run_preflight
from calibration.rig_io import RigIO
from calibration.zeroing import DEFAULT_PRETENSION_MM, zero_tendons
from controller.rig_config import default_rig_path, load_rig
from simulator.plant import Plant
from simulator.sim_process import SimProcess, rig_on_sim
from tdcr.sim_check import truth_errors
from tests._sim import assert_registration_of_the_built_robot, lockstep_rig

# one worker runs this module: its module fixture is set up once (pytest-xdist, loadgroup)
pytestmark = pytest.mark.xdist_group("calibration_sim")

HIDDEN = {
    # the rig file keeps the drawing's axial offset (10.0 mm; the example rig's is touched off)
    "marker_offset_mm = [0.0, 0.0, 11.1]": "marker_offset_mm = [0.0, 0.0, 10.0]",
    "tendon_slack_mm = [0.0, 0.0, 0.0, 0.0]": "tendon_slack_mm = [0.8, -0.3, 0.5, 1.2]",
    "base_in_tracker_mm = [35.0, -20.0, -1200.0]": "base_in_tracker_mm = [-60.0, 45.0, -1100.0]",
    "base_in_tracker_rotvec = [0.05, -0.03, 0.2]": "base_in_tracker_rotvec = [0.12, 0.08, -0.6]",
    # the controller is told the drawing's axial offset (the rig file's 10.0 mm), x/y unknown
    "marker_offset_mm = [0.8, -0.5, 11.2]": "marker_offset_mm = [1.5, -1.0, 12.0]",
}


def _rig_file(tmp: Path, extra: dict[str, str] | None = None) -> Path:
    text = default_rig_path().read_text()
    for old, new in {**HIDDEN, **(extra or {})}.items():
        assert old in text, old
        text = text.replace(old, new)
    path = tmp / "rig.toml"
    path.write_text(text)
    return path


@contextlib.contextmanager
def _rig_io(path: Path):
    rig = load_rig(path)
    with SimProcess("--lockstep", "--rig", str(path)) as sp, \
            rig_on_sim(sp, rig, shutdown=True) as (drives, client, tools):
        yield rig, RigIO(drives, client, rig, lockstep=True, tools=tools)


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """One calibration run: pre-flight, zeroing, registration (about 45 s of robot time), by
    ``tdcr.sim_check.run_on_sim`` (``python -m tdcr.sim_check``; the online replica's
    calibration on ``tdcr sim``, benchmarks.online_replica.calibrate_on_sim). Its steps are
    watched: the results as they were returned, and a marker frame at the straight pose the
    zeroing ends in (0.3 s after it, before the registration sweep)."""
    import tdcr.sim_check as sim_check

    # at the lockstep tests' control rate (tests/_sim.py): the calibration's accuracy at the
    # shipped rate is tests/test_calibrate.py's
    drawn = _rig_file(tmp_path_factory.mktemp("calib"))
    path = lockstep_rig(drawn.with_name("rig-100hz.toml"), drawn)
    rig = load_rig(path)
    seen: dict = {}

    def preflight(io):
        seen["preflight"] = run_preflight(io)
        return seen["preflight"]

    def zeroing(io):
        seen["zero"] = zero_tendons(io)
        return seen["zero"]

    def registration(io, rig_, zero_mm):
        io.hold(0.3)
        f = io.last_frame
        seen["straight_marker"] = (f.position_mm, f.quaternion)
        seen["reg"] = register(io, rig_, zero_mm)
        return seen["reg"]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sim_check, "run_preflight", preflight)
        mp.setattr(sim_check, "zero_tendons", zeroing)
        mp.setattr(sim_check, "register", registration)
        res = sim_check.run_on_sim(path)
    # what run_on_sim reports is what the steps returned
    assert res["preflight"] == seen["preflight"].to_dict()
    assert res["zeroing"] == seen["zero"].to_dict()
    assert res["registration"] == seen["reg"].to_dict()
    assert res["zeroing_s"] == seen["zero"].duration_s > 0
    assert res["registration_s"] == seen["reg"].duration_s > 0
    assert 0 < res["preflight_s"] < res["duration_s"] and res["wall_s"] > 0
    errs = truth_errors(rig, seen["zero"], seen["reg"])
    assert all(res[k] == v for k, v in errs.items()), (res, errs)
    return {"rig": rig, "preflight": seen["preflight"], "zero": seen["zero"], "reg": seen["reg"],
            "robot_s": res["duration_s"], "straight_marker": seen["straight_marker"]}


def test_preflight_passes_on_a_working_rig(calibrated):
    pre = calibrated["preflight"]
    assert pre.ok, pre.to_dict()
    assert [c.name for c in pre.checks] == ["drives", "encoders", "tracker"]


def test_zero_found_within_0_05_mm_of_the_hidden_truth(calibrated):
    rig, zero = calibrated["rig"], calibrated["zero"]
    pp = rig.plant
    truth = np.asarray(pp.tendon_slack_mm) + pp.pretension_n / pp.tendon_stiffness_n_per_mm
    assert np.allclose(truth, Plant(rig).zero_mm)
    assert DEFAULT_PRETENSION_MM == pytest.approx(pp.pretension_n / pp.tendon_stiffness_n_per_mm)
    err = np.asarray(zero.zero_mm) - truth
    assert np.max(np.abs(err)) < 0.05, err
    assert np.max(np.abs(np.asarray(zero.taut_mm) - pp.tendon_slack_mm)) < 0.05
    # pretensioned at the zero: every current above its no-load value
    assert all(c > n for c, n in zip(zero.current_at_zero_ma, zero.no_load_ma, strict=True))


def test_registration_recovers_the_hidden_transform_and_marker_offset(calibrated):
    rig, reg = calibrated["rig"], calibrated["reg"]
    tp = rig.plant.tracker
    R_true = Rotation.from_rotvec(tp.base_in_tracker_rotvec).as_matrix()
    # the registration fitted with the true axial offset, as after a touch-off (exact)
    reg = reg.with_marker_axial(tp.marker_offset_mm[2])
    t_err = np.linalg.norm(reg.t_tb - np.asarray(tp.base_in_tracker_mm))
    r_err = math.degrees(Rotation.from_matrix(reg.R_tb @ R_true.T).magnitude())
    o_err = np.linalg.norm(np.asarray(reg.marker_offset_mm) - np.asarray(tp.marker_offset_mm))
    errs = truth_errors(rig, calibrated["zero"], reg)
    assert_registration_of_the_built_robot(errs)
    assert o_err < 0.3, (t_err, r_err, o_err)
    assert reg.residual_rms_mm < 0.3
    assert reg.duration_s > 0
    assert errs["registration_error_mm"] == pytest.approx(t_err)
    assert errs["registration_error_deg"] == pytest.approx(r_err)
    assert errs["marker_offset_xy_error_mm"] == pytest.approx(o_err)
    assert errs["marker_axial_error_mm"] == pytest.approx(0.0, abs=1e-12)
    # as calibrated, with the drawing's 10.0 mm: the base origin sits 2 mm (less the robot's
    # length error) off along the axis
    given = calibrated["reg"]
    assert given.marker_offset_mm[2] == 10.0
    off = truth_errors(rig, calibrated["zero"], given)
    assert off["marker_axial_error_mm"] == pytest.approx(-2.0)
    assert_registration_of_the_built_robot(off)
    assert off["registration_axial_error_mm"] > 1.0, off
    # the whole routine is well inside the 15 minutes of robot time
    assert calibrated["robot_s"] < 15 * 60


def test_registered_tip_matches_the_straight_pose(calibrated):
    """The registration maps a straight-pose marker frame back to a tip near (0, 0, s)."""
    rig, reg = calibrated["rig"], calibrated["reg"]
    tip = reg.tip_in_base(calibrated["straight_marker"][0], calibrated["straight_marker"][1])
    # measured 1.00 mm (0.33, 0.94 across): the built robot's asymmetry tilts the fitted axis
    # by up to 0.25 deg (tests/_sim.py), 0.9 mm over the 200 mm lever; the axial part is the
    # length error less the axial offset's
    assert np.linalg.norm(tip - np.array([0.0, 0.0, rig.robot.length_mm])) < 1.6


def test_preflight_names_a_tool_out_of_view(tmp_path):
    path = _rig_file(tmp_path, {"dropout_prob = 0.005 ": "dropout_prob = 1.0 "})
    with _rig_io(path) as (_, io):
        check = check_tracker(io, seconds=0.2)
    assert not check.ok
    assert "missing" in check.detail and "line of sight" in check.hint
