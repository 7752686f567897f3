"""``benchmarks.faults``: its JSON has a row of the documented keys per case (two cheap cases
here, refused before anything moves; the whole matrix is the benchmark's, docs/controller.md)."""

from __future__ import annotations

import json

import pytest

from benchmarks.faults import CASES, main

KEYS = {"ended_safe", "logs_complete", "summary_written", "recovered", "exit_code",
        "expected_exit_code", "detected_ms"}


def test_the_matrix_names_the_22_cases_of_issue_19_and_the_camera_of_issue_20():
    names = [c.name for c in CASES]
    assert len(names) == len(set(names)) == 25
    assert {"exception_in_cycle", "tracker_unplugged", "can_transport_lost", "drive_reboot",
            "learner_hung", "learner_crash_loop", "stall_300ms", "outlier_burst",
            "second_tool", "sigterm_bring_up", "sigterm_calibration", "camera_moved",
            "camera_moved_with_reference", "camera_moved_rule_off"} <= set(names)


@pytest.mark.slow
def test_refused_inputs_are_rows_of_the_documented_keys(sim_bundle, tmp_path):
    out = tmp_path / "faults.json"
    rc = main(["--cases", "bad_rig_file,tampered_bundle", "--bundle",
               str(sim_bundle["root"] / "current"), "--out", str(tmp_path / "work"),
               "--json", str(out)])
    doc = json.loads(out.read_text())
    assert rc == 0 and doc["all_ok"], json.dumps(doc["cases"], indent=1)[-3000:]
    for name in ("bad_rig_file", "tampered_bundle"):
        row = doc["cases"][name]
        assert KEYS <= set(row), sorted(KEYS - set(row))
        assert row["exit_code"] == row["expected_exit_code"] == 2
        assert row["stop_reason"] == "BAD_INPUT" and row["recovered"] is None
        assert row["summary_written"] and row["ended_safe"] and row["logs_complete"]
    assert "rate_hz" in doc["cases"]["bad_rig_file"]["stop_text"]
    assert "sha256" in doc["cases"]["tampered_bundle"]["stop_text"]
