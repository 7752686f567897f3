"""benchmarks.tip_filter: runs, writes its JSON, and shows the corner fix it is there to show."""

from __future__ import annotations

import json

import pytest

from benchmarks import tip_filter

pytestmark = pytest.mark.learned  # rerun on another CPU's code paths: tests/test_cpu_paths.py


def test_benchmark_writes_json_and_adaptive_beats_current_at_corners(tmp_path, capsys):
    out = tmp_path / "tf.json"
    assert tip_filter.main(["--json", str(out), "--loops", "1", "--seeds", "1",
                            "--trajectory", "rectangle", "--lag-s", "0.01"]) == 0
    doc = json.loads(out.read_text())
    res = doc["lags_s"]["0.01"]["trajectories"]["rectangle"]
    assert set(res) == set(tip_filter.FILTERS)
    cur, new = res["current"], res["adaptive"]
    assert new["corner_mean_mm"] < 0.6 * cur["corner_mean_mm"], (new, cur)
    assert new["outliers_taken"] == 0 and new["outliers"] > 0
    assert new["rms_smooth_mm"] < 1.05 * cur["rms_smooth_mm"]
    assert doc["tick_us"]["adaptive"] > 0
    assert "| rectangle | adaptive |" in capsys.readouterr().out
