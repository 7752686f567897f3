"""``benchmarks.robustness``: the plant sampler, the rig files, and the results' assembly on
fabricated sessions (no session runs here: a full family is the benchmark's, not a test's)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from benchmarks.robustness import (
    GOALS,
    RANGES,
    _has_field,
    levelled_tilt_deg,
    plant_record,
    plant_session,
    rig_toml,
    safety_events,
    sample_plants,
    skipped_notes,
    summarize,
    write_rigs,
)
from controller.model_names import DEFAULT_INVERSE_MODEL
from controller.rig_config import PlantParams, load_rig
from simulator.plant import Plant
from tdcr.experiments.sessions import SessionResult

RANGE = {r.key: r for r in RANGES}


def test_the_sampler_is_seeded_and_each_plant_stands_alone():
    a, b = sample_plants(5, seed=3), sample_plants(5, seed=3)
    assert [s.drawn for s in a] == [s.drawn for s in b]
    # plant i depends on (seed, i) only: more plants do not change the first ones
    assert [s.drawn for s in sample_plants(2, seed=3)] == [s.drawn for s in a[:2]]
    other = sample_plants(5, seed=4)
    assert all(x.drawn["length_mm"] != y.drawn["length_mm"] for x, y in zip(a, other,
                                                                             strict=True))
    assert len({s.drawn["length_mm"] for s in a}) == 5
    with pytest.raises(ValueError):
        sample_plants(0)


def test_every_draw_is_in_its_range_and_lands_in_the_rig_values():
    d_nominal = load_rig().robot.tendon_radius_mm
    samples = sample_plants(40, seed=0)
    for s in samples:
        for r in RANGES:
            vals = s.drawn[r.key] if r.per_tendon else [s.drawn[r.key]]
            assert len(vals) == (4 if r.per_tendon else 1)
            assert all(r.lo <= v <= r.hi for v in vals), (s.key, r.key, vals)
        p, robot = s.plant, s.robot
        assert 150.0 <= s.true_length_mm <= 300.0
        # the drawing is off the true length by up to 2 %, and the plant knows the difference
        drawn = robot["length_mm"]
        assert drawn != s.true_length_mm
        assert abs(drawn - s.true_length_mm) <= 0.02 * s.true_length_mm + 1e-9
        assert p["length_error_mm"] == pytest.approx(s.true_length_mm - drawn, abs=1e-9)
        assert robot["disk_count"] * robot["disk_spacing_mm"] == pytest.approx(drawn,
                                                                               rel=1e-12)
        assert 17.0 <= robot["disk_spacing_mm"] <= 23.0  # ~20 mm
        assert all(abs(e) <= 0.05 * d_nominal + 1e-12 for e in p["tendon_radius_error_mm"])
        assert p["tendon_slack_mm"] == s.drawn["plant.tendon_slack_mm"]
        # anisotropic: 2-3 times larger along the camera's axis than across it
        axial, across = p["tracker"]["noise_axial_mm"], p["tracker"]["noise_mm"]
        assert axial == s.drawn["plant.tracker.noise_axial_mm"] and 0.1 <= axial <= 0.4
        assert 2.0 <= axial / across <= 3.0
        assert 0.0 <= s.payload_g <= 100.0 and "payload_g" not in p  # hung after calibration
        assert s.circle_diameter_mm == pytest.approx(120.0 * drawn / 200.0)
    # the family spans its ranges (40 uniform draws reach the outer quarters)
    lengths = [s.true_length_mm for s in samples]
    assert min(lengths) < 187.5 and max(lengths) > 262.5
    errs = [s.drawn["length_error_pct"] for s in samples]
    assert min(errs) < -1.0 and max(errs) > 1.0


def test_fields_the_config_lacks_are_skipped_and_named():
    s = sample_plants(1, seed=0)[0]
    for r in RANGES:
        if not r.key.startswith("plant."):
            continue
        path = r.key.split(".")[1:]
        node = s.plant
        for name in path[:-1]:
            node = node.get(name, {})
        if _has_field(PlantParams, path):
            assert node[path[-1]] == s.drawn[r.key] and r.key not in s.skipped
        else:
            assert path[-1] not in node and r.key in s.skipped
    assert _has_field(PlantParams, ["tracker", "noise_mm"])
    assert not _has_field(PlantParams, ["tracker", "no_such_field"])
    assert not _has_field(PlantParams, ["friction_coeff", "x"])
    notes = skipped_notes([s])
    assert len(notes) == len(s.skipped)
    assert all(any(k in n for n in notes) for k in s.skipped)


def test_rig_files_load_and_the_plant_builds_them(tmp_path):
    for s in sample_plants(4, seed=1):
        plant_path, ctrl_path = write_rigs(s, tmp_path / s.key)
        plant_rig, ctrl_rig = load_rig(plant_path), load_rig(ctrl_path)
        for rig in (plant_rig, ctrl_rig):  # the controller knows the drawing
            assert rig.robot.length_mm == s.robot["length_mm"]
            assert rig.robot.disk_count == s.robot["disk_count"]
            assert rig.robot.tendon_radius_mm == load_rig().robot.tendon_radius_mm
            assert rig.learning == load_rig().learning and rig.loop == load_rig().loop
            assert rig.safety == load_rig().safety and rig.feedback == load_rig().feedback
        pp = plant_rig.plant
        assert pp.length_error_mm == s.plant["length_error_mm"]
        assert list(pp.tendon_angle_error_deg) == s.plant["tendon_angle_error_deg"]
        assert pp.tracker.latency_s == s.plant["tracker"]["latency_s"]
        assert pp.payload_g == 0.0  # calibrated unloaded
        plant = Plant(plant_rig)
        assert plant.s == pytest.approx(s.true_length_mm, abs=1e-9)  # the true length
        assert abs(plant.s - ctrl_rig.robot.length_mm) <= 0.02 * plant.s + 1e-9
        # the controller's file holds no hidden truth at all
        assert "[plant" not in ctrl_path.read_text()
        assert "plant" not in tomllib.loads(ctrl_path.read_text())
        assert ctrl_rig.plant == PlantParams()


def test_a_levelled_base_changes_the_tilt_and_no_draw(tmp_path):
    shipped = load_rig().plant.base_tilt_deg
    assert math.hypot(*shipped) > 0.0  # the default family's bases are tilted
    tx, ty = levelled_tilt_deg(0.1)
    assert math.hypot(tx, ty) == pytest.approx(0.1)  # 0.1 deg from level
    assert math.atan2(ty, tx) == pytest.approx(math.atan2(shipped[1], shipped[0]))
    assert levelled_tilt_deg(0.0) == (0.0, 0.0)
    for bad in (-0.1, math.nan, 11.0):
        with pytest.raises(ValueError, match="base tilt"):
            levelled_tilt_deg(bad)
    default, levelled = sample_plants(3, seed=0), sample_plants(3, seed=0, base_tilt_deg=0.1)
    assert [s.drawn for s in default] == [s.drawn for s in levelled]
    for a, b in zip(default, levelled, strict=True):
        assert "base_tilt_deg" not in a.plant and a.params()["base_tilt_deg"] == list(shipped)
        assert b.params()["base_tilt_deg"] == [tx, ty]
        plant_path, _ = write_rigs(b, tmp_path / b.key)
        assert load_rig(plant_path).plant.base_tilt_deg == pytest.approx((tx, ty))


def test_rig_toml_round_trips():
    data = {"name": "x \"q\"", "a": {"f": 1e-8, "i": 3, "b": True, "l": [0.5, -2.0],
                                    "sub": {"s": "hold"}}}
    assert tomllib.loads(rig_toml(data)) == data


def test_the_session_is_the_suites_on_a_scaled_circle_without_controller_overrides():
    s = sample_plants(1, seed=2)[0]
    sess = plant_session(s)
    args = sess.run_args(Path("c.json"), Path("o"), "remote://127.0.0.1:1", "/dev/x")
    assert "--set" not in args  # the shipped controller settings
    assert args[args.index("--trajectory-size") + 1] == f"diameter_mm={s.circle_diameter_mm!r}"
    assert sess.sim_set == (f"plant.payload_g={s.payload_g!r}",)
    assert sess.learning and sess.loops == 10 and sess.stop_after_application == 1
    assert args[args.index("--model") + 1] == DEFAULT_INVERSE_MODEL == "ccminn-pull"
    paper = plant_session(s, "ccminn").run_args(Path("c.json"), Path("o"),
                                                "remote://127.0.0.1:1", "/dev/x")
    assert paper[paper.index("--model") + 1] == "ccminn"


# ------------------------------------------------------------------------- the assembly


def _loop(i: int, mvdpe: float, before: str, after: str, length: float = 250.0) -> dict:
    return {"loop": i, "mvdpe_mm": mvdpe, "rmvdpe_pct": 100.0 * mvdpe / length,
            "max_vdpe_mm": 3 * mvdpe, "mvdpe_3d_mm": mvdpe, "mode_before": before,
            "mode_after": after}


def _summary(loops: list[dict], stop: str = "RUN_COMPLETE", **extra) -> dict:
    return {"length_mm": 250.0, "application_mode_reached":
            any(lp["mode_after"] == "APPLICATION" for lp in loops),
            "stop": {"reason": stop, "text": stop.lower().replace("_", " ")},
            "loops": loops, "safety": {"OK": 100, "CLAMPED": 0, "RATE_LIMITED": 7,
                                       "HELD_TRACKER_LOST": 0},
            "learner_restarts": 0, "filter": {"accepted": 10, "gated": 2}, **extra}


def _truth(values: list[float]) -> dict:
    return {"matched": 1.0, "loops": [
        {"loop": i + 1, "mvdpe_mm": 0.0, "max_vdpe_mm": 0.0, "true_mvdpe_mm": v,
         "true_max_vdpe_mm": 2 * v, "points": 100, "true_points": 100}
        for i, v in enumerate(values)]}


LEARNED = [_loop(1, 20.0, "LEARNING", "LEARNING"), _loop(2, 3.0, "LEARNING", "LEARNING"),
           _loop(3, 2.0, "LEARNING", "APPLICATION"), _loop(4, 1.5, "APPLICATION", "APPLICATION")]
CAL = {"registration_residual_rms_mm": 0.1, "robot_time_s": 47.0}
WALL = {"calibration": 30.0, "session": 60.0, "total": 90.0}


def _result(tmp_path: Path, key: str, summary: dict | None, truth: dict | None = None,
            error: str = "") -> SessionResult:
    s = plant_session(sample_plants(1)[0])
    return SessionResult(s, tmp_path / key, summary=summary, error=error, truth=truth)


def test_a_plant_record_takes_the_open_loop_loop_and_its_truth(tmp_path):
    s = sample_plants(1, seed=0)[0]
    rec = plant_record(s, CAL, _result(tmp_path, "a", _summary(LEARNED),
                                       _truth([21.0, 3.2, 2.3, 0.7])), 1.0, WALL)
    assert rec["completed"] and rec["reason"] is None
    assert rec["mvdpe_loop"] == "application" and rec["mvdpe_mm"] == 1.5
    assert rec["true_mvdpe_mm"] == 0.7 and rec["true_maxvdpe_mm"] == pytest.approx(1.4)
    assert rec["lmvdpe_mm"] == 2.0 and rec["true_lmvdpe_mm"] == 2.3
    assert rec["loops_to_threshold"] == 3  # 2.0 mm = 0.8 % of 250 mm, loop 2 was 1.2 %
    assert rec["safety_events"] == {"stop": None, "rate_limited": 7,
                                    "tracker_frames_gated": 2}
    assert rec["params"]["true_length_mm"] == s.true_length_mm
    assert rec["calibration"] == CAL and rec["wall_s"] == WALL
    json.dumps(rec, allow_nan=False)


def test_failed_and_unconverged_plants_are_recorded_with_their_reason(tmp_path):
    s = sample_plants(1, seed=0)[0]
    # calibration failed: no session, the reason kept
    cal_failed = plant_record(s, None, None, 1.0, {"total": 5.0},
                              "RuntimeError: tdcr calibrate exited with 1")
    assert not cal_failed["completed"] and "calibrate" in cal_failed["reason"]
    assert cal_failed["true_mvdpe_mm"] is None and cal_failed["loops_to_threshold"] is None
    # a safety stop: its measurements are kept, the plant is not completed
    stopped = plant_record(s, CAL, _result(tmp_path, "b", _summary(
        LEARNED[:2], stop="TRACKER_LOST"), _truth([21.0, 3.2])), 1.0, WALL)
    assert not stopped["completed"] and "tracker lost" in stopped["reason"]
    assert stopped["safety_events"]["stop"] == "tracker lost"
    assert stopped["mvdpe_loop"] == "last learning" and stopped["mvdpe_mm"] == 3.0
    assert stopped["true_mvdpe_mm"] == 3.2 and stopped["loops_to_threshold"] is None
    # never below the threshold in 10 loops: completed, the last loop's figure, no loops
    never = [_loop(i, 5.0, "LEARNING", "LEARNING") for i in range(1, 11)]
    slow = plant_record(s, CAL, _result(tmp_path, "c", _summary(never)), 1.0, WALL)
    assert slow["completed"] and slow["mvdpe_loop"] == "last learning"
    assert slow["true_mvdpe_mm"] is None and slow["truth_error"] is None
    # the session did not start
    broken = plant_record(s, CAL, _result(tmp_path, "d", None, error="RuntimeError: no sim"),
                          1.0, WALL)
    assert not broken["completed"] and broken["reason"] == "RuntimeError: no sim"
    for rec in (cal_failed, stopped, slow, broken):
        json.dumps(rec, allow_nan=False)


def test_safety_events_name_the_stop_and_the_non_zero_counts():
    ev = safety_events({"stop": {"reason": "OUT_OF_RANGE_OUTPUT",
                                 "text": "model output out of range"},
                        "safety": {"OK": 5, "HELD_OUT_OF_RANGE": 40, "CLAMPED": 0},
                        "learner_restarts": 1})
    assert ev == {"stop": "model output out of range", "held_out_of_range": 40,
                  "learner_restarts": 1}


def _rec(true_mvdpe, loops, completed=True) -> dict:
    return {"key": "p", "completed": completed, "true_mvdpe_mm": true_mvdpe,
            "loops_to_threshold": loops, "reason": None if completed else "x"}


def test_the_summary_has_the_distribution_and_judges_the_goals():
    good = [_rec(v, n) for v, n in ((0.4, 3), (0.5, 4), (0.55, 2), (0.9, 5))]
    res = summarize(good, 123.0, ["a note"], {"plants": 4})
    assert res["total"] == 4 and res["completed"] == 4
    assert res["true_mvdpe_mm"] == {"median": pytest.approx(0.525), "worst": 0.9, "n": 4}
    assert res["loops_to_threshold_worst"] == 5 and res["wall_s"] == 123.0
    assert [g["met"] for g in res["goals"]] == [True, True, True, True]
    assert res["notes"] == ["a note"] and res["options"] == {"plants": 4}
    assert {r["key"] for r in res["ranges"]} == set(RANGE)
    assert GOALS["true_mvdpe_worst_mm"] == 1.0
    json.dumps(res, allow_nan=False)
    # one plant beyond 1 mm, one at 6 loops: those goals missed, the others met
    bad = summarize([*good[:3], _rec(1.2, 6)], 1.0)
    assert [g["met"] for g in bad["goals"]] == [True, False, False, True]
    assert bad["true_mvdpe_mm"]["worst"] == 1.2 and bad["loops_to_threshold_worst"] == 6
    # a failed plant without figures: it misses every goal over all plants, never dropped
    failed = summarize([*good[:3], _rec(None, None, completed=False)], 1.0)
    assert failed["total"] == 4 and failed["completed"] == 3
    assert failed["true_mvdpe_mm"]["n"] == 3 and len(failed["plants"]) == 4
    assert [g["met"] for g in failed["goals"]] == [False, False, False, False]
    assert failed["goals"][3]["measured"] == "3/4"
    nan = summarize([_rec(math.nan, 2)], 1.0)
    assert nan["plants"][0]["true_mvdpe_mm"] is None and nan["true_mvdpe_mm"]["n"] == 0
    json.dumps(nan, allow_nan=False)


def test_a_failed_commands_reason_is_its_last_lines_not_its_command(tmp_path):
    from benchmarks.robustness import _tail

    log = tmp_path / "calibrate.log"
    log.write_text("python -m tdcr.cli calibrate --rig x\nINFO registration\n\n"
                   "tdcr calibrate: failed: RegistrationError: residual 1.3 mm\n")
    assert _tail(log) == ("INFO registration | tdcr calibrate: failed: RegistrationError: "
                          "residual 1.3 mm")
    assert _tail(tmp_path / "missing.log") == ""
