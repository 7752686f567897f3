"""The paper's protocol in the replica of online learning (benchmarks.online_replica): learn
until a loop is below the switch level, then freeze; what the proposed update settings reach. The
comparison with the update as it was is printed by the benchmark, not asserted: its figure moves
with the CPU's code paths (docs/models.md, "Reproducibility across CPUs")."""

from __future__ import annotations

import json

import pytest
import torch

from benchmarks.online_replica import (
    BEFORE_SPEC,
    LAST_LOOP_RATIO_REFERENCE,
    main,
    proposed_rig,
    run_replica,
)
from controller.rig_config import load_rig

pytestmark = pytest.mark.learned  # rerun on another CPU's code paths: tests/test_cpu_paths.py

SWITCH_PCT = 0.9  # the monitor's threshold - band on the default rig
GOAL_PCT = 0.5  # the application RMVDPE goal (the benchmark's summary: 0.5 % = 1.0 mm)


@pytest.fixture(scope="module")
def runs():
    rig = load_rig()
    before = run_replica(rig, "circle", loops=6, freeze_below_pct=SWITCH_PCT, **BEFORE_SPEC)
    # FTRL's settings against each other (the L-BFGS refinement: tests/test_ccminn_fit.py)
    after = run_replica(proposed_rig(rig), "circle", loops=6, freeze_below_pct=SWITCH_PCT,
                        refine_iterations=0)
    return before, after


def test_the_model_is_frozen_after_the_switch(runs) -> None:
    _, after = runs
    sw = after.switch_loop
    assert sw is not None and after.rmvdpe_pct[sw - 1] < SWITCH_PCT
    assert all(r >= SWITCH_PCT for r in after.rmvdpe_pct[:sw - 1])
    assert len(after.accepted) == sw  # no update once frozen
    assert after.application_pct is not None
    # a frozen model on a repeatable plant: the application loops agree closely
    app = after.rmvdpe_pct[sw:]
    assert max(app) - min(app) < 0.2 * max(app)


def test_proposed_update_switches_by_loop_5_and_applies_below_the_goal(runs) -> None:
    """The proposed update reaches the paper's protocol goals: switched by loop 5, the frozen
    model's loops under 0.5 % RMVDPE (1 mm). Measured: switch at loop 3 and 0.33 % (native
    here), 0.36 % (MKL_CBWR=COMPATIBLE, ATEN default), 0.29 % (MKL_CBWR=AVX2). How much better
    it is than the update before it moves with the CPU's code paths, so that comparison is the
    benchmark's (``python -m benchmarks.online_replica``, "proposed vs before")."""
    before, after = runs
    assert before.rmvdpe_pct[0] == pytest.approx(after.rmvdpe_pct[0])  # same start
    assert after.switch_loop is not None and after.switch_loop <= 5
    assert after.application_pct is not None and after.application_pct < GOAL_PCT
    assert after.rmvdpe_pct[-1] < GOAL_PCT


def test_benchmark_prints_proposed_beside_before(tmp_path, capsys) -> None:
    """The comparison the suite no longer asserts: both settings case by case, in the printed
    table and the JSON, the ratio of the last loops beside the reference. Measured through a
    calibration file (``--calibration``: what a calibration of the shipped rig finds, the
    marker's axial offset the rig file's), not the benchmark's own calibration on ``tdcr sim``
    (15-25 s, paid here and again in tests/test_cpu_paths.py): that one is
    ``tdcr.sim_check.run_on_sim`` (tests/test_calibration_sim.py's calibration) under
    ``calibrate_on_sim`` (test_calibrate_on_sim_makes_the_replicas_calibration)."""
    rig = load_rig()
    found = (*rig.plant.tracker.marker_offset_mm[:2], rig.tracker.marker_offset_mm[2])
    cal_path = tmp_path / "calibration.json"
    _calibration(rig, found).save(cal_path)
    out = tmp_path / "replica.json"
    threads = torch.get_num_threads()
    try:
        assert main(["--json", str(out), "--quick", "--loops", "2",
                     "--refine-iterations", "0", "--calibration", str(cal_path)]) == 0
    finally:
        torch.set_num_threads(threads)  # the benchmark runs torch on one thread
    doc = json.loads(out.read_text())
    assert doc["measured_with"] == str(cal_path)
    cases = {c["learning"]: c for c in doc["cases"]}
    assert set(cases) == {"before", "proposed"}
    (row,) = doc["proposed_vs_before"]
    assert row["before_last_pct"] == cases["before"]["rmvdpe_pct"][-1]
    assert row["proposed_last_pct"] == cases["proposed"]["rmvdpe_pct"][-1]
    assert row["last_ratio"] == pytest.approx(row["proposed_last_pct"] / row["before_last_pct"])
    assert doc["last_loop_ratio_reference"] == LAST_LOOP_RATIO_REFERENCE
    assert doc["refine_iterations"] == 0 and cases["proposed"]["accepted"]
    text = capsys.readouterr().out
    assert "proposed vs before" in text and f"{row['last_ratio']:6.3f}" in text


def test_a_run_can_start_from_learned_weights_and_replay_pools(runs) -> None:
    """The load protocol's pieces (benchmarks.load_protocol): a run from another run's final
    weights, and updates that also train on the previous pool, seen by the refine hook."""
    _, after = runs
    rig = proposed_rig(load_rig())
    sizes: list[int] = []
    again = run_replica(rig, "circle", loops=3, start_weights=after.final_weights,
                        replay_pools=1, refine=lambda tr, tips, lengths: sizes.append(len(tips)))
    assert again.rmvdpe_pct[0] < 0.5 * after.rmvdpe_pct[0]  # not the CC pretraining's start
    assert sizes == [100, 200, 200]
    assert again.final_weights is not None and again.final_weights.shape == \
        after.final_weights.shape


def _calibration(rig, marker_offset_mm):
    """A calibration result holding the simulator's hidden registration and zero, with the
    given marker offset: what a perfect calibration would find (the test knows the truth)."""
    from scipy.spatial.transform import Rotation

    from calibration.registration import Registration
    from calibration.result import CalibrationResult
    from calibration.zeroing import ZeroingResult
    from simulator.plant import Plant

    tr = rig.plant.tracker
    zero = tuple(float(v) for v in Plant(rig).zero_mm)
    four = (0.0,) * 4
    zeroing = ZeroingResult(zero, zero, 0.0, four, four, four, (0,) * 4, zero, four, 0.0)
    quat = Rotation.from_rotvec(tr.base_in_tracker_rotvec).as_quat(scalar_first=True)
    reg = Registration(tuple(quat), tuple(tr.base_in_tracker_mm), tuple(marker_offset_mm),
                       (1.0, 0.0, 0.0, 0.0), True, 0.0, 0.0, (), (), 0, 0)
    return CalibrationResult.of(rig, zeroing, reg)


def test_the_replica_measures_through_a_calibration_as_the_controller_does() -> None:
    """With a calibration, the replica's tip comes from the marker's pose through the
    registration: the true one reproduces the truth run (the encoders' counts aside), the
    rig file's marker offset along the tip's axis (touched off, 0.1 mm short; the calibration
    takes it) sees a bent tip 0.1 mm x sin(tilt) off in x-y."""
    import numpy as np

    from benchmarks.online_replica import _measurement
    from simulator.plant import Plant

    rig = load_rig()
    exact_cal = _calibration(rig, rig.plant.tracker.marker_offset_mm)
    # the registration estimates the offset across the tip's axis; along it, it takes the
    # rig file's nominal (not observable)
    found = (*rig.plant.tracker.marker_offset_mm[:2], rig.tracker.marker_offset_mm[2])
    nominal_cal = _calibration(rig, found)
    plant = Plant(rig)
    st = plant.move_to(plant.zero_mm + np.array([-6.0, 0.0, 6.0, 0.0]))  # bent towards +x
    tilt = float(np.degrees(np.arccos(st.tip_R[2, 2])))
    assert tilt > 15.0, tilt
    tip, modules = _measurement(rig, plant, exact_cal)(st)
    assert np.allclose(tip, st.tip_mm, atol=1e-9)
    assert np.allclose(modules, plant.module_mm, atol=0.5 / rig.drives.counts_per_mm + 1e-12)
    tip, _ = _measurement(rig, plant, nominal_cal)(st)
    off_xy = float(np.hypot(*(tip - st.tip_mm)[:2]))
    # |given - true| x sin(tilt): the offset's error seen across the tip's axis
    axial_error = abs(rig.tracker.marker_offset_mm[2] - rig.plant.tracker.marker_offset_mm[2])
    assert axial_error > 0.05
    assert off_xy == pytest.approx(axial_error * np.sin(np.radians(tilt)), rel=0.05)
    truth = run_replica(rig, "circle", loops=1)
    exact = run_replica(rig, "circle", loops=1, calibration=exact_cal)
    assert exact.rmvdpe_pct[0] == pytest.approx(truth.rmvdpe_pct[0], abs=1e-4)
    # the true figure is kept beside (the measured one has the replica's 0.125 mm noise)
    assert exact.true_rmvdpe_pct == truth.true_rmvdpe_pct
    assert abs(truth.true_rmvdpe_pct[0] - truth.rmvdpe_pct[0]) < 0.1


def test_calibrate_on_sim_makes_the_replicas_calibration(monkeypatch) -> None:
    """The benchmark's default calibration: ``tdcr.sim_check.run_on_sim``'s zeroing and
    registration (that run itself: tests/test_calibration_sim.py) as the calibration result of
    the rig file it calibrated, and a line saying so."""
    import tdcr.sim_check
    from benchmarks.online_replica import calibrate_on_sim
    from controller.rig_config import default_rig_path

    rig = load_rig()
    made = _calibration(rig, rig.plant.tracker.marker_offset_mm)
    seen: list[str] = []

    def run_on_sim(path, lockstep=True):
        seen.append(str(path))
        assert lockstep
        return {"zeroing": made.zeroing.to_dict(), "registration": made.registration.to_dict(),
                "wall_s": 12.0}

    monkeypatch.setattr(tdcr.sim_check, "run_on_sim", run_on_sim)
    said: list[str] = []
    cal = calibrate_on_sim(say=said.append)
    assert seen == [str(default_rig_path())]
    assert cal.to_dict() == made.to_dict()
    assert len(said) == 1 and "lockstep, 12 s" in said[0] and "residual 0.000 mm" in said[0]
