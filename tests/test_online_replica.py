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
    table and the JSON, the ratio of the last loops beside the reference."""
    out = tmp_path / "replica.json"
    threads = torch.get_num_threads()
    try:
        assert main(["--json", str(out), "--quick", "--loops", "2",
                     "--refine-iterations", "0"]) == 0
    finally:
        torch.set_num_threads(threads)  # the benchmark runs torch on one thread
    doc = json.loads(out.read_text())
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
