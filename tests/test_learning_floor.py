"""benchmarks.learning_floor: the final model's fit of the pairs that trained it, from a run
folder (run log, summary, weights, rig file)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from benchmarks.learning_floor import session_floor
from controller.learning.online_training import antagonist_targets, pulled_errors_mm
from controller.models import make_inverse_model
from controller.models.ccminn import set_cc_identity
from controller.models.weights import save_weights
from controller.records.run_log import COLUMNS

pytestmark = pytest.mark.learned  # rerun on another CPU's code paths: tests/test_cpu_paths.py

N_POINTS = 10
PERIOD_S = 1.0
TICK_S = 0.01
ZERO_MM = np.array([0.2, 0.21, 0.22, 0.23])


def test_only_the_pulled_tendon_of_a_pair_counts() -> None:
    target = np.array([[199.0, 200.5, 201.0, 199.5]])  # pulled: tendons 1 and 4
    pred = target + np.array([[0.1, 5.0, 7.0, -0.2]])
    np.testing.assert_allclose(pulled_errors_mm(pred, target), [0.1, -0.2])


def _run_folder(tmp_path, rig, offset_mm: float, cc_shift_mm: float = 0.0):
    """A run folder of two loops (learning, then application) whose logged cable lengths are
    the saved model's outputs at the logged tips, tendon 1's shifted by ``offset_mm``; with
    ``cc_shift_mm`` the model is the constant-curvature one and the lengths are its outputs
    at tips that far in x from the logged ones (a plant that moved: smooth, learnable)."""
    s, D = rig.robot.length_mm, rig.robot.tendon_radius_mm
    model = make_inverse_model("ccminn", s, D, seed=2)
    # the CC form (eq. 7): each pair's cables on both sides of s, so that the shorter one is
    # the pulled one after the mirror too (an untrained net can put both above s)
    set_cc_identity(model)
    run = tmp_path / "run"
    run.mkdir()
    save_weights(run / "weights_final.safetensors", model)
    shutil.copy(rig.source, run / "rig.toml")
    t = np.arange(0.0, 2 * PERIOD_S + 0.05, TICK_S)
    ang = 2 * np.pi * t / PERIOD_S
    tips = np.stack([40 * np.cos(ang), 40 * np.sin(ang)], axis=1)
    with torch.no_grad():
        lengths = model(torch.as_tensor(tips + np.array([cc_shift_mm, 0.0]), dtype=torch.float32)
                        ).numpy().astype(float)
    lengths[:, 0] += offset_mm
    lengths = antagonist_targets(lengths, s)  # the released tendons as the learner sees them
    pos = ZERO_MM + s - lengths
    cols = {c: np.zeros(len(t)) for c in COLUMNS}
    cols["t_s"] = cols["traj_t_s"] = t
    cols["filtered_x_mm"], cols["filtered_y_mm"] = tips[:, 0], tips[:, 1]
    cols["filtered_z_mm"] = np.full(len(t), 190.0)
    for i in range(4):  # the pool takes the setpoints sent (learning.pair_lengths)
        cols[f"cmd_p{i + 1}_mm"] = pos[:, i]
        cols[f"act_p{i + 1}_mm"] = pos[:, i] + 0.5  # the encoders: not what the pool took
    lines = [",".join(COLUMNS)]
    for r in range(len(t)):
        lines.append(",".join("learning" if c == "mode" else f"{cols[c][r]:.6f}"
                              for c in COLUMNS))
    (run / "run_log.csv").write_text("\n".join(lines) + "\n")
    loops = [{"mvdpe_mm": 1.5, "mode_before": "LEARNING", "mode_after": "APPLICATION"},
             {"mvdpe_mm": 0.7, "mode_before": "APPLICATION", "mode_after": "APPLICATION"}]
    (run / "summary.json").write_text(json.dumps({
        "points_per_loop": N_POINTS, "loop_period_s": PERIOD_S, "loops": loops,
        "model": "weights x.safetensors (ccminn-v1)"}))
    return run, lengths


@pytest.mark.parametrize("offset_mm", [0.0, 0.1])
def test_fit_of_the_crossing_loop_pairs(tmp_path, rig, offset_mm) -> None:
    run, lengths = _run_folder(tmp_path, rig, offset_mm)
    row = session_floor(run, ZERO_MM, lbfgs_iterations=0)
    assert row is not None
    assert row["crossing_loop"] == 1 and row["lmvdpe_mm"] == 1.5
    assert row["open_loop_mvdpe_mm"] == 0.7
    # loop 1's points: tendon 1 is the pulled one of its pair on part of the circle
    idx = (np.arange(N_POINTS) * PERIOD_S / N_POINTS / TICK_S).round().astype(int)
    pulled_1 = np.mean(lengths[idx, 0] < lengths[idx, 2])
    want = offset_mm * pulled_1 / 2  # mean over the 2 x n pulled entries
    assert row["fit_mm"] == pytest.approx(want, abs=2e-4)
    gain = rig.robot.length_mm / (2 * rig.robot.tendon_radius_mm)
    assert row["fit_tip_mm"] == pytest.approx(row["fit_mm"] * gain)


def test_a_converged_fit_gets_closer(tmp_path, rig) -> None:
    run, _ = _run_folder(tmp_path, rig, 0.0, cc_shift_mm=2.0)
    row = session_floor(run, ZERO_MM, lbfgs_iterations=300)
    assert row["fit_mm"] > 0.05
    assert row["converged_fit_mm"] < 0.5 * row["fit_mm"]


def test_a_session_that_never_switched_is_skipped(tmp_path, rig) -> None:
    run, _ = _run_folder(tmp_path, rig, 0.0)
    summary = json.loads((run / "summary.json").read_text())
    for lp in summary["loops"]:
        lp["mode_before"] = lp["mode_after"] = "LEARNING"
    (run / "summary.json").write_text(json.dumps(summary))
    assert session_floor(run, ZERO_MM, lbfgs_iterations=0) is None
