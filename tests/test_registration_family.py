"""benchmarks.registration_family: one plant of the family through the sweep, the fit and the
truth's judgement, written as JSON."""

from __future__ import annotations

import json

from benchmarks.registration_family import main


def test_one_plant_is_registered_and_judged_by_the_truth(tmp_path, capsys):
    out = tmp_path / "rf.json"
    assert main(["--seeds", "0", "--plants", "1", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    (row,) = data["plants"]
    assert row["seed"] == 0 and row["plant"] == "plant-00"
    # seed 0's plant-00 is registered to 0.12 mm: a fit that read its lopsided bend as a tilted
    # base (the fit before 2026-12-21) left 1.3 mm
    assert row["tip_error_xy_mm_at_bend"] < 0.5, row
    assert 0.0 < row["residual_rms_mm"] < 1.0, row
    assert data["tip_error_xy_mm_at_bend"]["n"] == 1
    assert "plant-00" in capsys.readouterr().out
