"""``tdcr experiment``: the protocol, the tables, and one short experiment end to end."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from controller.loop.safety import SafetyFilter, Verdict
from controller.model_names import DEFAULT_INVERSE_MODEL
from controller.rig_config import RigConfigError, load_rig, overrides_from_assignments
from tdcr.experiments.protocol import (
    SuiteOptions,
    free_space_sessions,
    resolve_names,
    transfer_sessions,
)
from tdcr.experiments.report import goals, render_report
from tdcr.experiments.sessions import Session, SessionResult
from tdcr.experiments.tables import mean_cell, mean_over, session_row


def _loop(i: int, mvdpe: float, before: str, after: str) -> dict:
    return {"loop": i, "mvdpe_mm": mvdpe, "rmvdpe_pct": mvdpe / 2.0, "max_vdpe_mm": 3 * mvdpe,
            "mvdpe_3d_mm": mvdpe, "mode_before": before, "mode_after": after}


SUMMARY = {"length_mm": 200.0, "application_mode_reached": True,
           "stop": {"text": "run complete", "reason": "RUN_COMPLETE"},
           "loops": [_loop(1, 20.0, "LEARNING", "LEARNING"), _loop(2, 1.9, "LEARNING", "LEARNING"),
                     _loop(3, 1.6, "LEARNING", "APPLICATION"),
                     _loop(4, 1.2, "APPLICATION", "APPLICATION")]}


def test_session_row_has_the_papers_columns():
    row = session_row(SUMMARY)
    assert row["frmvdpe_pct"] == 10.0 and row["fmvdpe_mm"] == 20.0
    assert row["lrmvdpe_pct"] == 0.8 and row["lmvdpe_mm"] == 1.6  # the loop that switched
    assert row["reduction_pct"] == pytest.approx(92.0)
    assert row["mvdpe_mm"] == 1.2 and row["maxvdpe_mm"] == pytest.approx(3.6)  # open-loop run
    assert row["rmaxvdpe_pct"] == pytest.approx(1.8)  # 3.6 mm of 200 mm
    assert row["loops_to_threshold"] == 2  # 0.95 % < 1 % at loop 2
    assert row["loops_learning"] == 3


def test_an_excited_first_loop_reports_the_models_miss_and_no_threshold():
    """Loop 1 excited (its setpoints off the path): its F... columns are the model's miss, the
    path figure is kept beside, and an excited loop below 1 % is not the threshold's loop."""
    first = _loop(1, 1.5, "LEARNING", "LEARNING") | {
        "excited": True, "model_mvdpe_mm": 14.0, "model_max_vdpe_mm": 20.0}
    s = dict(SUMMARY, loops=[first, *SUMMARY["loops"][1:]])
    row = session_row(s)
    assert row["fmvdpe_mm"] == 14.0 and row["frmvdpe_pct"] == pytest.approx(7.0)
    assert row["fmaxvdpe_mm"] == 20.0 and row["frmaxvdpe_pct"] == pytest.approx(10.0)
    assert row["fmvdpe_path_mm"] == 1.5
    assert row["reduction_pct"] == pytest.approx(100.0 * (1 - 0.8 / 7.0))
    assert row["loops_to_threshold"] == 2  # loop 1 (0.75 %) was excited


def _truth(true_mvdpe: list[float], true_points: list[int] | None = None) -> dict:
    """A truth join (``truth_figures``'s form) with these true MVDPE per loop (100 points)."""
    pts = true_points or [100] * len(true_mvdpe)
    return {"matched": 1.0, "loops": [
        {"loop": i + 1, "mvdpe_mm": 0.0, "max_vdpe_mm": 0.0, "true_mvdpe_mm": v,
         "true_max_vdpe_mm": 2 * v, "points": 100, "true_points": n}
        for i, (v, n) in enumerate(zip(true_mvdpe, pts, strict=True))]}


def test_true_columns_come_from_the_same_loops_as_the_trackers():
    """true_lmvdpe is the loop lmvdpe is (the last learning one), true_mvdpe the open-loop
    run's; without a truth log every true column is None, never the tracker's."""
    row = session_row(SUMMARY, truth=_truth([21.0, 2.1, 1.7, 1.3]))
    assert row["lmvdpe_mm"] == 1.6 and row["true_lmvdpe_mm"] == 1.7
    assert row["true_lmaxvdpe_mm"] == pytest.approx(3.4)
    assert row["mvdpe_mm"] == 1.2 and row["true_mvdpe_mm"] == 1.3
    assert row["true_maxvdpe_mm"] == pytest.approx(2.6)
    assert row["per_loop_true_mvdpe_mm"] == [21.0, 2.1, 1.7, 1.3] and row["truth_joined"]
    none = session_row(SUMMARY)
    assert not none["truth_joined"] and none["per_loop_true_mvdpe_mm"] == [None] * 4
    assert all(none[c] is None for c in ("true_mvdpe_mm", "true_maxvdpe_mm", "true_lmvdpe_mm",
                                         "true_lmaxvdpe_mm"))
    # a loop whose join misses a point is n/a, not a mean over fewer points
    part = session_row(SUMMARY, truth=_truth([21.0, 2.1, 1.7, 1.3], [100, 100, 100, 99]))
    assert part["true_mvdpe_mm"] is None and part["true_lmvdpe_mm"] == 1.7
    # a mean over repeats: the true one only when every repeat has it
    cell = mean_cell([row, none], ("mvdpe_mm", "true_mvdpe_mm"))
    assert cell["mvdpe_mm"] == pytest.approx(1.2) and cell["true_mvdpe_mm"] is None
    assert cell["n"] == 2 and cell["n_true"] == 1
    both = mean_cell([row, row], ("true_mvdpe_mm",))
    assert both["true_mvdpe_mm"] == pytest.approx(1.3) and both["n_true"] == 2


def test_report_prints_the_true_figure_beside_the_trackers_or_n_a():
    from tdcr.experiments.report import TRANSFER

    assert TRANSFER.index("true_mvdpe_mm") == TRANSFER.index("mvdpe_mm") + 1
    joined = {"mvdpe_mm": 1.25, "true_mvdpe_mm": 1.61, "maxvdpe_mm": 3.0,
              "true_maxvdpe_mm": 3.5}
    results = {"transfer": {"circle->rectangle": joined,
                            "circle->triangle": {"mvdpe_mm": 1.5, "true_mvdpe_mm": None}},
               "means": {}, "options": {}, "wall_s": 60.0}
    lines = render_report(results, []).splitlines()
    head = next(ln for ln in lines if ln.startswith("| trained on"))
    assert "| MVDPE mm | true MVDPE mm |" in head
    joined_row = next(ln for ln in lines if ln.startswith("| circle | rectangle"))
    assert "| 1.25 (1.65) | 1.61 |" in joined_row  # tracker (paper) | true
    bare = next(ln for ln in lines if ln.startswith("| circle | triangle"))
    assert "| 1.50 (1.46) | n/a |" in bare


def test_session_row_without_open_loop_run_has_no_open_loop_figures():
    s = dict(SUMMARY, loops=SUMMARY["loops"][:2], application_mode_reached=False)
    row = session_row(s, threshold_pct=0.5)
    assert math.isnan(row["mvdpe_mm"]) and row["loops_to_threshold"] is None


def test_means_over_repeats_and_trajectories():
    a, b = session_row(SUMMARY), session_row(dict(SUMMARY, loops=[
        _loop(1, 30.0, "LEARNING", "APPLICATION"), _loop(2, 0.8, "APPLICATION", "APPLICATION")]))
    cell = mean_cell([a, b], ("frmvdpe_pct", "mvdpe_mm", "loops_to_threshold"))
    assert cell["frmvdpe_pct"] == pytest.approx(12.5) and cell["mvdpe_mm"] == pytest.approx(1.0)
    assert cell["n"] == 2 and len(cell["repeats"]) == 2
    assert cell["threshold_reached"] == "1/2" and cell["loops_to_threshold_max"] == 2
    m = mean_over([{"frmvdpe_pct": 10.0, "lrmvdpe_pct": 1.0, "reduction_pct": 0.0},
                   {"frmvdpe_pct": 20.0, "lrmvdpe_pct": 0.5, "reduction_pct": 0.0}],
                  ("frmvdpe_pct", "lrmvdpe_pct", "reduction_pct"))
    assert m["reduction_pct"] == pytest.approx(100 * (1 - 0.75 / 15))  # from the mean F and L


def test_experiment_names_pull_in_what_they_need():
    assert resolve_names(["transfer"]) == ["free-space", "transfer"]
    assert resolve_names(["closed-loop"]) == ["free-space", "constant-load", "variable-load",
                                              "closed-loop"]
    assert len(resolve_names(["all"])) == 5
    with pytest.raises(ValueError, match="unknown experiment 'free'"):
        resolve_names(["free"])


def test_protocol_sessions(tmp_path):
    o = SuiteOptions(repeats=2, trajectories=("circle", "triangle"))
    fs = free_space_sessions(o)
    assert len(fs) == 8 and {s.model for s in fs} == {DEFAULT_INVERSE_MODEL, "fnn"}
    assert all(f"plant.tracker.seed={s.repeat}" in s.sim_set for s in fs)
    # transfer needs the trained weights: only what exists is scheduled
    out = tmp_path / "s"
    out.mkdir()
    (out / "weights_final.safetensors").write_bytes(b"x")
    done = {"circle-ccminn-r0": SessionResult(fs[0], out, summary=SUMMARY)}
    tr = transfer_sessions(o, done)
    assert [(s.key, s.trajectory, s.learning) for s in tr] == [
        ("circle-to-triangle-r0", "triangle", False)]
    args = tr[0].run_args(tmp_path / "c.json", tmp_path / "o", "remote://127.0.0.1:1", "/dev/x")
    assert "--no-learning" in args and args[args.index("--weights") + 1].endswith(
        "weights_final.safetensors")
    assert "safety.out_of_travel=clamp" in args
    # a session on the rig's own settings, with a sized trajectory
    own = dataclasses.replace(tr[0], controller_set=(), trajectory_size=("diameter_mm=90",))
    args = own.run_args(tmp_path / "c.json", tmp_path / "o", "remote://127.0.0.1:1", "/dev/x")
    assert "--set" not in args
    assert args[args.index("--trajectory-size") + 1] == "diameter_mm=90"
    with pytest.raises(ValueError, match="trajectories"):
        SuiteOptions(trajectories=("star",))
    # the pull input's suite: its free-space CCMINN sessions start that network (the later
    # experiments take their weights files, which name it)
    pull = free_space_sessions(SuiteOptions(repeats=1, trajectories=("circle",),
                                            ccminn_model="ccminn-pull"))
    cc = next(s for s in pull if s.key == "circle-ccminn-r0")
    args = cc.run_args(tmp_path / "c.json", tmp_path / "o", "remote://127.0.0.1:1", "/dev/x")
    assert args[args.index("--model") + 1] == "ccminn-pull"
    with pytest.raises(ValueError, match="ccminn_model"):
        SuiteOptions(ccminn_model="fnn")


def test_overrides_from_assignments():
    o = overrides_from_assignments(["plant.payload_g=50", "plant.payload_mode=pulley",
                                    "plant.tracker.seed=3", 'safety.out_of_travel="clamp"'])
    rig = load_rig(overrides=o)
    assert rig.plant.payload_g == 50.0 and rig.plant.payload_mode == "pulley"
    assert rig.plant.tracker.seed == 3 and rig.safety.out_of_travel == "clamp"
    with pytest.raises(RigConfigError, match=r"SECTION\.KEY=VALUE"):
        overrides_from_assignments(["payload_g"])
    with pytest.raises(RigConfigError, match="payload_mode"):
        load_rig(overrides=overrides_from_assignments(["plant.payload_mode=sideways"]))


def test_out_of_travel_clamp_is_the_papers_limit_protection(rig):
    beyond = np.array([40.0, -40.0, 0.0, 0.0])  # beyond the modules' +-25 mm travel
    held = SafetyFilter(rig)
    assert held.apply(beyond) is Verdict.HELD_OUT_OF_RANGE
    clamp = SafetyFilter(rig.replace(safety=rig.safety.__class__(
        **{**rig.safety.__dict__, "out_of_travel": "clamp"})), rate_hz=1e-3)
    assert clamp.apply(beyond) is not Verdict.HELD_OUT_OF_RANGE
    assert clamp.setpoint[0] == pytest.approx(rig.safety.tendon_max_mm)  # clamped, in one step
    assert clamp.setpoint[1] == pytest.approx(rig.safety.tendon_min_mm)


def test_goals_and_report_say_what_was_missed():
    results = {"free_space": {"circle": {"ccminn": {"loops_to_threshold_max": 4}}},
               "means": {"free_space": {"ccminn": {"mvdpe_mm": 1.2}, "fnn": {}}},
               "wall_s": 100.0, "options": {"repeats": 1}}
    g = {x["goal"].split(":")[0] + x["goal"][-12:]: x for x in goals(results)}
    assert any(not x["met"] and x["measured"] == 1.2 for x in g.values())
    assert any(x["met"] and x["measured"] == 4 for x in g.values())
    text = render_report(results, [])
    assert "| NO |" in text and "Free space (Table 2)" in text


@pytest.mark.slow
def test_short_free_space_experiment_end_to_end(sim_bundle, fast_rig, tmp_path):
    """One short experiment through the real stack: the report, the JSON and the figures.

    Its output folder starts with the suite's calibration of the shipped rig (the sim_bundle
    fixture's calibration.json, zeroed and registered on ``tdcr sim --lockstep`` as the
    experiment's own ``calibrate_once`` does): the experiment takes a calibration it finds
    there and runs on it. ``calibrate_once`` itself: the test after this one. The sessions run
    at the lockstep tests' control rate (tests/_sim.py)."""
    import shutil

    from tdcr.experiments.cli import run_and_report

    out = tmp_path / "exp"
    out.mkdir()
    given = sim_bundle["root"] / "current" / "calibration.json"
    shutil.copyfile(given, out / "calibration.json")
    opts = SuiteOptions(repeats=1, max_loops=3, fnn_loops=1, loop_period_s=3.0,
                        trajectories=("circle",), jobs=2)
    results = run_and_report(["free-space"], out, opts, str(fast_rig))
    assert (out / "calibration.json").read_bytes() == given.read_bytes()  # used, not remade
    on_disk = json.loads((out / "results.json").read_text())
    cc = on_disk["free_space"]["circle"]["ccminn"]
    fnn = on_disk["free_space"]["circle"]["fnn"]
    assert cc["n"] == 1 and fnn["n"] == 1, on_disk.get("failed_sessions")
    assert cc["frmvdpe_pct"] > 1.0 and cc["lrmvdpe_pct"] < cc["frmvdpe_pct"]  # it learned
    assert fnn["frmvdpe_pct"] > cc["frmvdpe_pct"]  # the de novo FNN is far worse, as in the paper
    assert on_disk["wall_s"] > 0 and results["wall_s"] == on_disk["wall_s"]
    report = (out / "report.md").read_text()
    assert "Free space (Table 2)" in report and "(9.27)" in report  # the paper's FRMVDPE beside
    for name in ("free_space_paths.png", "free_space_mvdpe_per_loop.png"):
        png = out / "figures" / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f"figures/{name}" in report
    run_dir = out / "sessions" / "free-space" / "circle-ccminn-r0"
    assert (run_dir / "run_log.csv").exists() and (run_dir / "weights_final.safetensors").exists()
    console = (run_dir / "console.log").read_text()
    assert "(forked from the controller host)" in console.splitlines()[0]
    assert "run folder:" in console  # the forked tdcr run's own output, after the command line
    assert json.loads((run_dir / "rig_overrides.json").read_text()) == {
        "safety": {"out_of_travel": "clamp"}}
    # the simulator's truth log, in the session's folder, joined after the run: every row of
    # the run log explained, and the true figures beside the tracker's in the JSON
    truth = json.loads((run_dir / "truth_figures.json").read_text())
    assert truth["matched"] == 1.0 and (run_dir / "truth_log.csv").exists()
    assert on_disk["truth_not_joined"] == {}
    row = cc["repeats"][0]
    assert row["truth_joined"] and cc["n_true"] == 1
    last = truth["loops"][row["loops_learning"] - 1]
    assert row["true_lmvdpe_mm"] == last["true_mvdpe_mm"] == cc["true_lmvdpe_mm"]
    assert row["per_loop_true_mvdpe_mm"] == [lp["true_mvdpe_mm"] for lp in truth["loops"]]
    for got, want in zip(truth["loops"], row["per_loop_mvdpe_mm"], strict=True):
        assert got["mvdpe_mm"] == pytest.approx(want, abs=1e-3)  # the join's sampling is ours
        assert abs(got["true_mvdpe_mm"] - got["mvdpe_mm"]) < 3.0
    assert fnn["repeats"][0]["per_loop_true_mvdpe_mm"][0] is not None
    assert "| true LMVDPE mm |" in report and "| true MVDPE mm |" in report
    # not the tracker's figure copied: the true tips the join used are off the filtered ones
    # by the hidden marker offset (1.2 mm from the nominal along the tip's axis, 0.3-0.5 mm
    # in x-y at the circle's bend), the tracker's noise and, on these 3 s loops, the filter's
    # lag (median 1.27 mm here); a join to the wrong rows would be tens of mm off
    from controller.records.run_log import read_run_log
    from simulator.truth_log import read_truth_log, true_tips_for_run_log

    log = read_run_log(run_dir / "run_log.csv")
    tips = true_tips_for_run_log(log, read_truth_log(run_dir / "truth_log.csv"),
                                 truth["counts_per_mm"])
    moving = log["traj_t_s"] > 0
    gap = np.hypot(log["filtered_x_mm"] - tips[:, 0], log["filtered_y_mm"] - tips[:, 1])[moving]
    assert 0.15 < float(np.median(gap)) < 5.0, np.median(gap)
    assert row["true_lmvdpe_mm"] != row["lmvdpe_mm"]


def test_calibrate_once_zeroes_and_registers_on_the_simulated_rig(tmp_path, monkeypatch):
    """The experiment's calibration: a ``tdcr sim --lockstep`` of the rig, the rig brought up
    on it and ``zero_and_register`` given a lockstep RigIO on the live rig, its result saved as
    the calibration file of that rig. The zeroing and registration themselves are stood in
    for (they are ``tdcr calibrate``'s and ``tdcr run --calibrate``'s: the sim_bundle fixture
    and tests/test_realtime_e2e.py): they hold the rig 0.2 s and return a known result."""
    from test_online_replica import _calibration

    import calibration.calibrate
    from calibration.result import CalibrationResult
    from tdcr.experiments.suite import calibrate_once

    rig = load_rig()
    known = _calibration(rig, rig.plant.tracker.marker_offset_mm)
    seen = {}

    def zero_and_register(io, rig_):
        seen["rig"], seen["lockstep"] = rig_, io.lockstep
        io.hold(0.2)
        seen["robot_s"], seen["frame"] = io.robot_time_s, io.last_frame
        return known.zeroing, known.registration

    monkeypatch.setattr(calibration.calibrate, "zero_and_register", zero_and_register)
    path = calibrate_once(rig, tmp_path / "calibration.json")
    assert path == tmp_path / "calibration.json"
    assert seen["rig"] is rig and seen["lockstep"] is True
    assert seen["robot_s"] >= 0.2 and seen["frame"] is not None  # the rig ticked and tracked
    assert CalibrationResult.load(path, rig).to_dict() == known.to_dict()


def test_session_result_names_a_failed_start(tmp_path):
    from tdcr.experiments.sessions import run_session

    s = Session("bad", "free-space", "circle", sim_set=("plant.payload_mode=sideways",))
    r = run_session(s, tmp_path / "none.json", tmp_path / "bad")
    assert not r.ok and "did not start" in r.error


def test_sessions_of_two_experiments_with_one_key_stay_apart(tmp_path, monkeypatch):
    """constant-load and variable-load both have ``circle-ccminn-r0``: each keeps its own."""
    from tdcr.experiments import sessions as mod

    monkeypatch.setattr(mod, "run_session", lambda s, c, out, rig_path=None, host=None:
                        SessionResult(s, out, summary={"condition": s.condition}))
    a = Session("circle-ccminn-r0", "constant-load", "circle", condition="constant_load")
    b = Session("circle-ccminn-r0", "variable-load", "circle", condition="variable_load")
    res = mod.run_sessions([a, b], tmp_path / "c.json", tmp_path, jobs=2)
    assert res["constant-load/circle-ccminn-r0"].summary["condition"] == "constant_load"
    assert res["variable-load/circle-ccminn-r0"].out == tmp_path / "variable-load" / b.key
    with pytest.raises(ValueError, match="share an experiment and key"):
        mod.run_sessions([a, a], tmp_path / "c.json", tmp_path)
