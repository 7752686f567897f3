"""The paper's protocol in the replica of online learning (benchmarks.online_replica): learn
until a loop is below the switch level, then freeze; the proposed update settings against the
update as it was."""

from __future__ import annotations

import pytest

from benchmarks.online_replica import BEFORE_SPEC, proposed_rig, run_replica
from controller.rig_config import load_rig

SWITCH_PCT = 0.9  # the monitor's threshold - band on the default rig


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


def test_proposed_update_switches_sooner_and_applies_a_more_precise_model(runs) -> None:
    before, after = runs
    assert before.rmvdpe_pct[0] == pytest.approx(after.rmvdpe_pct[0])  # same start
    assert after.switch_loop is not None and after.switch_loop <= 5
    assert before.switch_loop is None or after.switch_loop <= before.switch_loop
    assert before.application_pct is None or after.application_pct < before.application_pct
    # the floor itself, loop 6 of both runs (before may still be learning there)
    assert after.rmvdpe_pct[-1] < 0.75 * before.rmvdpe_pct[-1]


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
