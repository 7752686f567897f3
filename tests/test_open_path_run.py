"""An open path end to end: ``tdcr run --trajectory OPEN.csv`` on ``tdcr sim --lockstep`` runs
it once, judges and learns it a pool's worth of points at a time (the last segment shorter),
ends when the path is done, and the truth join reads it back."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from _sim import start_run

from calibration.result import CalibrationResult
from controller.rig_config import load_rig
from simulator.sim_process import SimProcess
from simulator.truth_log import truth_figures

POOL = 20  # points per pool and per judged segment here (4 s at a point every 0.2 s)


@pytest.fixture(scope="module")
def calibration_file(sim_bundle) -> Path:
    path = sim_bundle["root"] / "current" / "calibration.json"
    CalibrationResult.load(path, load_rig())
    return path


def test_an_open_path_runs_once_learning_a_pool_at_a_time(calibration_file, fast_rig, tmp_path):
    path = tmp_path / "arc.csv"
    # a half circle of r = 50 mm and back along a smaller one, 11 s in its own timing
    rows = [(0.2 * k, 50 * math.cos(math.pi * k / 30), 50 * math.sin(math.pi * k / 30))
            for k in range(31)]
    rows += [(6.0 + 0.2 * k, -50 + 20 * (1 - math.cos(math.pi * k / 25)),
              -10 * math.sin(math.pi * k / 25)) for k in range(1, 26)]
    path.write_text("# path: open\nt_s,x_mm,y_mm\n"
                    + "".join(f"{t:.3f},{x:.4f},{y:.4f}\n" for t, x, y in rows))
    out, truth = tmp_path / "run", tmp_path / "truth.csv"
    with SimProcess("--lockstep", "--rig", str(fast_rig), "--truth-log", str(truth)) as sp:
        proc = start_run(sp, out, "--calibration", str(calibration_file), "--trajectory",
                         str(path), "--set", f"learning.pool_capacity={POOL}")
        _, err = proc.communicate(timeout=240)
    assert proc.returncode == 0, err[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["stop"]["reason"] == "RUN_COMPLETE" and "the path is done" in s["stop"]["text"]
    assert s["trajectory_closed"] is False and s["segment_points"] == POOL
    n = s["points_per_loop"]
    assert n == 56  # 11 s at a point every 0.2 s, both ends included
    assert len(s["loops"]) == math.ceil(n / POOL)  # 20, 20 and the last 16
    assert "segment 3:" in err and "loop 3:" not in err
    # a pool of each full learning segment went to the learner and came back
    assert len(s["weights_versions"]) >= 2
    fig = truth_figures(out, truth, load_rig(fast_rig))
    assert fig["matched"] == 1.0
    assert [f["points"] for f in fig["loops"]] == [POOL, POOL, n - 2 * POOL]
    for got, want in zip(fig["loops"], s["loops"], strict=True):
        assert got["mvdpe_mm"] == pytest.approx(want["mvdpe_mm"], abs=1e-3)
        assert abs(got["true_mvdpe_mm"] - got["mvdpe_mm"]) < 3.0
