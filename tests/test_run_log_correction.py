"""The run log's correction columns (closed-loop mode); logs written before them still read."""

from __future__ import annotations

import numpy as np

from controller.records.run_log import COLUMNS, read_run_log


def test_a_log_without_correction_columns_still_reads(tmp_path):
    old = COLUMNS[:COLUMNS.index("corr_l1_mm")]
    row = ["1.5"] + ["2.0"] * 19 + ["application", "3", "12.5"]
    path = tmp_path / "old.csv"
    path.write_text(",".join(old) + "\n" + ",".join(row) + "\n")
    data = read_run_log(path)
    assert data["t_s"].tolist() == [1.5] and data["mode"].tolist() == ["application"]
    assert data["lateness_us"].tolist() == [12.5]
    for i in (1, 2, 3, 4):
        assert np.isnan(data[f"corr_l{i}_mm"]).all() and len(data[f"corr_l{i}_mm"]) == 1
