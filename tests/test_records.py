"""Run records: a synthetic run folder (a real RunLog, summary.json from run.py's own summary
builder) listed by ``tdcr runs`` and written up by ``tdcr report``."""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest

from controller.learning.monitor import LoopRecord
from controller.metrics import trajectory_metrics
from controller.modes import Mode
from controller.records.atomic_io import atomic_write_json
from controller.records.run_log import RunLog, TickRecord
from tdcr.runs import (
    RUN_DIR_RE,
    RecordsError,
    list_runs,
    loop_table,
    paper_row,
    read_summary,
    report_main,
    resolve_run,
    run_dir_name,
    runs_main,
    write_report,
)

LOOPS = 3
ERR_MM = (3.0, 1.5, 0.5)  # radial error of the measured tip per loop


def _make_run(root, rig, name: str, loops: int = LOOPS) -> dict:
    """A run folder as tdcr run leaves it: run_log.csv and summary.json."""
    from controller.loop.control_loop import RunResult
    from controller.loop.safety import Stop, StopReason
    from controller.trajectories import make_trajectory
    from tdcr.run import RunOptions, _summary

    out = root / name
    out.mkdir(parents=True)
    traj = make_trajectory("circle", loop_period_s=2.0)
    n = traj.n_points
    pts = np.tile(traj.points, (loops, 1))
    err = np.repeat(ERR_MM[:loops], n)
    r = np.hypot(pts[:, 0], pts[:, 1])
    actual_xy = pts * (1.0 + err / r)[:, None]
    actual = np.column_stack([actual_xy, np.full(len(pts), 190.0)])
    actual[5] = np.nan  # a tracker dropout
    tm = trajectory_metrics(pts, actual, n, rig.robot.length_mm)
    with RunLog(out / "run_log.csv") as log:
        rec = TickRecord()
        for k in range(len(pts)):
            rec.set_scalars(k * traj.sample_period_s, int(Mode.LEARNING), k // n, 3.0)
            rec.desired[:] = pts[k]
            rec.measured[:] = actual[k]
            rec.filtered[:] = actual[k]
            log.put(rec)
    records = [LoopRecord(i, m, Mode.LEARNING,
                          Mode.APPLICATION if i == loops - 1 else Mode.LEARNING)
               for i, m in enumerate(tm.loops)]
    result = RunResult(stop=Stop.of(StopReason.RUN_COMPLETE, "all loops done"), loops=records,
                       ticks=len(pts), weights_versions=[(1, 2.0), (2, 4.0)])
    opts = RunOptions(rig=rig, out=out, trajectory="circle", loops=loops)
    summary = _summary(opts, traj, result, "synthetic")
    atomic_write_json(out / "summary.json", summary)
    return summary


@pytest.fixture
def runs(tmp_path, rig):
    root = tmp_path / "runs"
    summary = _make_run(root, rig, "20261213-101500-tdcr-default-circle")
    (root / "20261213-111500-tdcr-default-circle").mkdir()  # crashed: no summary
    (root / "20261213-111500-tdcr-default-circle" / "run_log.csv").write_text("t_s\n")
    return root, summary


def test_run_dir_name_is_stable_and_parsed():
    name = run_dir_name("TDCR Default", "figure-eight", when=0.0)
    m = RUN_DIR_RE.match(name)
    assert m is not None and name.endswith("-tdcr-default-figure-eight")
    assert m.group("rest") == "tdcr-default-figure-eight"
    assert RUN_DIR_RE.match("20261213-101500")  # the time-only folders of older runs


def test_list_runs_reads_summaries_and_flags_incomplete(runs):
    root, summary = runs
    listed = list_runs(root)
    assert [r.path.name for r in listed] == ["20261213-101500-tdcr-default-circle",
                                             "20261213-111500-tdcr-default-circle"]
    done, crashed = listed
    assert done.complete and done.rig == "tdcr-default" and done.trajectory == "circle"
    assert done.loops == LOOPS and done.stop == "RUN_COMPLETE"
    assert done.started == "2026-12-13 10:15:00"
    assert done.last_rmvdpe_pct == pytest.approx(summary["last_loop_rmvdpe_pct"])
    assert not crashed.complete and crashed.loops is None
    assert resolve_run("last", root) == done.path
    assert resolve_run(done.path.name, root) == done.path


def test_runs_cli_prints_one_row_per_run(runs, capsys):
    root, _ = runs
    assert runs_main(["--dir", str(root)]) == 0
    out = capsys.readouterr().out
    assert "101500-tdcr-default-circle" in out and "run_complete" in out
    assert "no summary" in out
    assert runs_main(["--dir", str(root / "nope")]) == 2


def test_report_writes_table_markdown_and_figures(runs, capsys):
    import matplotlib.image as mpimg

    root, summary = runs
    run = root / "20261213-101500-tdcr-default-circle"
    assert report_main([run.name, "--dir", str(root)]) == 0
    out = capsys.readouterr().out
    md = (run / "report.md").read_text()
    s = 200.0  # robot length of the example rig
    for loop, e in zip(summary["loops"], ERR_MM, strict=True):
        assert loop["mvdpe_mm"] == pytest.approx(e, rel=1e-6)
        assert f"| {loop['loop']} | {e:.3f} | {100 * e / s:.3f} |" in md
    row = paper_row(summary)
    assert row["RMVDPE Reduction"] == pytest.approx(100 * (ERR_MM[0] - ERR_MM[-1]) / ERR_MM[0])
    assert row["FRMaxVDPE"] == pytest.approx(100 * summary["loops"][0]["max_vdpe_mm"] / s)
    assert f"{row['RMVDPE Reduction']:.2f}" in md and f"{row['RMVDPE Reduction']:.2f}" in out
    assert "application" in md  # the mode after the last loop
    for fig in ("tip_path", "error_per_loop"):
        png = (run / "figures" / f"{fig}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
        img = mpimg.imread(io.BytesIO(png), format="png")
        assert img.shape[0] > 300 and img.shape[1] > 500
        assert f"figures/{fig}.png" in md
    # nothing half-written left behind
    assert not list(run.rglob(".*.tmp"))


def test_report_without_log_has_no_tip_figure(tmp_path, rig):
    root = tmp_path / "runs"
    _make_run(root, rig, "20261213-090000-r-circle", loops=2)
    run = root / "20261213-090000-r-circle"
    (run / "run_log.csv").unlink()
    written = write_report(run)
    assert set(written) == {"report", "error_per_loop"}
    assert "tip_path" not in (run / "report.md").read_text()


def test_bad_summaries_are_refused_with_the_file_named(tmp_path, capsys):
    run = tmp_path / "20261213-090000-x-circle"
    run.mkdir()
    with pytest.raises(RecordsError, match=r"summary\.json does not exist"):
        read_summary(run)
    (run / "summary.json").write_text("{not json")
    with pytest.raises(RecordsError, match="not readable JSON"):
        read_summary(run)
    (run / "summary.json").write_text(json.dumps({"rig": "x"}))
    assert report_main([str(run)]) == 2
    assert "is not a run summary" in capsys.readouterr().err
    with pytest.raises(RecordsError, match="not found"):
        resolve_run("missing", tmp_path)
    assert math.isnan(paper_row({"loops": [{"mvdpe_mm": 0.0, "rmvdpe_pct": 0.0,
                                            "max_vdpe_mm": 0.0}] * 2})["RMVDPE Reduction"])


def test_paper_row_of_an_excited_first_loop_takes_the_models_miss():
    """An excited first loop's tip near the path was the excitation's doing: its F... columns
    are the model's miss (the tip against the setpoints given), in mm and in % of s."""
    first = {"loop": 1, "mvdpe_mm": 4.0, "rmvdpe_pct": 2.0, "max_vdpe_mm": 9.0,
             "mvdpe_3d_mm": 4.5, "mode_after": "LEARNING", "excited": True,
             "model_mvdpe_mm": 14.0, "model_max_vdpe_mm": 20.0}
    last = {"loop": 2, "mvdpe_mm": 1.0, "rmvdpe_pct": 0.5, "max_vdpe_mm": 2.0,
            "mvdpe_3d_mm": 1.2, "mode_after": "APPLICATION"}
    row = paper_row({"loops": [first, last]})
    assert row["FMVDPE"] == 14.0 and row["FRMVDPE"] == pytest.approx(7.0)
    assert row["FMaxVDPE"] == 20.0 and row["FRMaxVDPE"] == pytest.approx(10.0)
    assert row["RMVDPE Reduction"] == pytest.approx(100 * (7.0 - 0.5) / 7.0)
    rows = loop_table({"loops": [first, last]})
    assert rows[0]["model miss MVDPE"] == 14.0 and rows[0]["mode after"].endswith("(excited)")
    assert rows[1]["model miss MVDPE"] == 1.0
