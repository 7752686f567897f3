"""The simulator's truth log: written per SYNC by ``tdcr sim --truth-log`` (a separate process,
lockstep, over the real transports), read back, and joined with a run log by encoder counts."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from controller.rig_config import load_rig
from simulator.plant import Plant
from simulator.sim_process import SimProcess, rig_on_sim
from simulator.truth_log import (
    COLUMNS,
    TruthLog,
    TruthLogError,
    read_truth_log,
    true_tips_for_run_log,
)


def test_truth_log_writes_whole_rows_and_refuses_what_it_must(tmp_path):
    path = tmp_path / "truth.csv"
    with TruthLog(path, capacity=8) as log:
        for k in range(5):
            assert log.record(0.004 * (k + 1), k + 1, np.array([k, -k, 2 * k, 0]),
                              np.array([1.0, 2.0, 200.0 + k]), np.array([4.0, 5.0, -1000.0]),
                              np.array([1.5, 1.0, 0.5, 0.25]))
    t = read_truth_log(path)
    assert set(t) == set(COLUMNS)
    assert t["sync"].tolist() == [1, 2, 3, 4, 5]
    assert t["enc_p3"].tolist() == [0, 2, 4, 6, 8]
    assert t["tip_z_mm"][-1] == pytest.approx(204.0)
    assert t["tension_4_n"].tolist() == [0.25] * 5
    with pytest.raises(TruthLogError, match="already exists"):
        TruthLog(path)
    bad = tmp_path / "other.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(TruthLogError, match="not a truth log"):
        read_truth_log(bad)


def _truth(enc: list[list[int]], z: list[float]) -> dict[str, np.ndarray]:
    e = np.array(enc, float)
    n = len(enc)
    out = {name: np.zeros(n) for name in COLUMNS}
    for i in range(4):
        out[f"enc_p{i + 1}"] = e[:, i]
    out["tip_z_mm"] = np.array(z, float)
    return out


def test_join_by_encoder_counts_in_order_with_repeats_and_gaps():
    cpm = 1000.0
    truth = _truth([[0, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0], [2, 0, 0, 0], [1, 0, 0, 0]],
                   [10.0, 11.0, 12.0, 13.0, 14.0])
    act = np.array([[0, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0], [2, 0, 0, 0],
                    [1, 0, 0, 0], [7, 0, 0, 0], [math.nan, 0, 0, 0]], float) / cpm
    run_log = {f"act_p{i + 1}_mm": act[:, i] for i in range(4)}
    tips = true_tips_for_run_log(run_log, truth, cpm)
    # in order: a repeated position takes its next SYNC, then keeps the last one; a position
    # the truth never had (or a NaN) gets NaN
    assert tips[:6, 2].tolist() == [10.0, 11.0, 12.0, 12.0, 13.0, 14.0]
    assert np.isnan(tips[6:]).all()


def test_sim_writes_the_truth_of_every_sync_and_it_is_the_plant(tmp_path):
    """Against ``tdcr sim --lockstep --truth-log``: one row per SYNC, the counts the drives
    reported, and a tip that the plant replayed at those counts reproduces."""
    rig = load_rig()
    path = tmp_path / "truth.csv"
    reported = []
    with SimProcess("--lockstep", "--truth-log", str(path)) as sp:
        with rig_on_sim(sp, rig, shutdown=True) as (drives, _client, _handle):
            start = drives.position_mm.copy()
            for k in range(150):
                drives.tick(start + np.array([1.0, -1.0, 0.5, -0.5]) * 3.0 * min(1.0, k / 100))
                assert drives.wait_for_tpdos(2.0)
                reported.append(np.rint(drives.position_mm * rig.drives.counts_per_mm))
    t = read_truth_log(path)
    n = len(t["sync"])
    assert t["sync"].tolist() == list(range(1, n + 1)) and n >= 150
    assert np.all(np.diff(t["t_s"]) == pytest.approx(1.0 / rig.loop.rate_hz))
    enc = np.column_stack([t[f"enc_p{i}"] for i in range(1, 5)])
    rows = {tuple(r) for r in enc.tolist()}
    assert all(tuple(r) in rows for r in np.array(reported).tolist())
    tips = np.column_stack([t["tip_x_mm"], t["tip_y_mm"], t["tip_z_mm"]])
    assert np.linalg.norm(tips[-1] - tips[0]) > 3.0  # the robot bent
    plant = Plant(rig)
    plant.reset()
    replay = np.array([plant.move_to(q).tip_mm.copy() for q in enc / rig.drives.counts_per_mm])
    # the true tip is the plant's at those counts (measured: 0.0015 mm at most, the counts'
    # rounding and the plant's settling between two SYNCs)
    assert np.max(np.linalg.norm(replay - tips, axis=1)) < 0.05


def test_sim_refuses_an_existing_truth_log(tmp_path):
    path = tmp_path / "truth.csv"
    path.write_text("keep me\n")
    proc = subprocess.run([sys.executable, "-m", "simulator.sim_process", "--lockstep",
                           "--truth-log", str(path)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "already exists" in proc.stderr and str(path) in proc.stderr
    assert path.read_text() == "keep me\n"
