"""``tdcr experiment``: the protocol, the tables, and one short experiment end to end."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from controller.rig_config import RigConfigError, load_rig, overrides_from_assignments
from controller.safety import SafetyFilter, Verdict
from simulator.experiments.protocol import (
    SuiteOptions,
    free_space_sessions,
    resolve_names,
    transfer_sessions,
)
from simulator.experiments.report import goals, render_report
from simulator.experiments.sessions import Session, SessionResult
from simulator.experiments.tables import mean_cell, mean_over, session_row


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
    assert len(fs) == 8 and {s.model for s in fs} == {"ccminn", "fnn"}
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
    with pytest.raises(ValueError, match="trajectories"):
        SuiteOptions(trajectories=("star",))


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
def test_short_free_space_experiment_end_to_end(tmp_path):
    """One short experiment through the real stack: the report, the JSON and the figures."""
    from simulator.experiments.cli import run_and_report

    out = tmp_path / "exp"
    opts = SuiteOptions(repeats=1, max_loops=2, fnn_loops=1, loop_period_s=3.0,
                        trajectories=("circle",), jobs=2)
    results = run_and_report(["free-space"], out, opts)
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


def test_session_result_names_a_failed_start(tmp_path):
    from simulator.experiments.sessions import run_session

    s = Session("bad", "free-space", "circle", sim_set=("plant.payload_mode=sideways",))
    r = run_session(s, tmp_path / "none.json", tmp_path / "bad")
    assert not r.ok and "did not start" in r.error


def test_sessions_of_two_experiments_with_one_key_stay_apart(tmp_path, monkeypatch):
    """constant-load and variable-load both have ``circle-ccminn-r0``: each keeps its own."""
    from simulator.experiments import sessions as mod

    monkeypatch.setattr(mod, "run_session", lambda s, c, out, rig_path=None, host=None:
                        SessionResult(s, out, summary={"condition": s.condition}))
    a = Session("circle-ccminn-r0", "constant-load", "circle", condition="constant_load")
    b = Session("circle-ccminn-r0", "variable-load", "circle", condition="variable_load")
    res = mod.run_sessions([a, b], tmp_path / "c.json", tmp_path, jobs=2)
    assert res["constant-load/circle-ccminn-r0"].summary["condition"] == "constant_load"
    assert res["variable-load/circle-ccminn-r0"].out == tmp_path / "variable-load" / b.key
    with pytest.raises(ValueError, match="share an experiment and key"):
        mod.run_sessions([a, a], tmp_path / "c.json", tmp_path)
