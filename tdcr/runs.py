"""Run records a lab keeps: ``tdcr runs`` lists the run folders, ``tdcr report RUN`` writes one
up in the paper's terms.

    tdcr runs [--dir runs]
    tdcr report RUN [--dir runs]      RUN: a folder, a folder name under --dir, or "last"

Run folders: ``runs/YYYYmmdd-HHMMSS-<rig>-<trajectory>/`` (local start time, then the rig name and
the trajectory, each reduced to ``[a-z0-9-]``; see :func:`run_dir_name`). Folders named by the time
alone (``runs/YYYYmmdd-HHMMSS``, what ``tdcr run`` wrote before) are read as well. A folder holds
``run_log.csv`` (one row per tick, :mod:`controller.records.run_log`), ``can.log`` (every CAN frame,
``candump -L`` format, :mod:`firmware_bridge.can_log`), ``rig.toml``, ``summary.json`` (written at
the end of the run, so a folder without one is a run still going or one that crashed),
``weights_final.safetensors`` and, when the run calibrated, ``calibration.json``.
``tdcr report`` counts the CAN log's frames by CANopen object (SYNC, RPDO, TPDO, ...).
``tdcr report`` adds ``report.md`` and ``figures/tip_path.png``, ``figures/error_per_loop.png``,
each written atomically.

Units: mm, percent of the robot length s, as in the summary.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from controller.records.atomic_io import atomic_write_bytes, atomic_write_text

__all__ = [
    "RUN_DIR_RE",
    "RecordsError",
    "RunInfo",
    "can_log_line",
    "list_runs",
    "loop_table",
    "main",
    "model_loop",
    "paper_row",
    "read_summary",
    "render_markdown",
    "report_main",
    "resolve_run",
    "run_dir_name",
    "runs_main",
    "write_report",
]

#: ``YYYYmmdd-HHMMSS`` then optionally ``-<rig>-<trajectory>`` (the rig may contain dashes).
RUN_DIR_RE = re.compile(r"^(?P<time>\d{8}-\d{6})(?:-(?P<rest>[a-z0-9-]+))?$")
REPORT_FILES = ("report.md", "figures/tip_path.png", "figures/error_per_loop.png")


class RecordsError(ValueError):
    """A run folder or its summary is missing or malformed; the message names the file."""


def _slug(text: str) -> str:
    s = re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")
    return s or "unnamed"


def run_dir_name(rig_name: str, trajectory: str, when: float | None = None) -> str:
    """``YYYYmmdd-HHMMSS-<rig>-<trajectory>`` for a run starting at ``when`` (s since the
    epoch, local time; None: now)."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(when))
    return f"{stamp}-{_slug(rig_name)}-{_slug(trajectory)}"


@dataclass(frozen=True)
class RunInfo:
    """One run folder as ``tdcr runs`` lists it; None where the summary does not tell."""

    path: Path
    started: str  # "YYYY-mm-dd HH:MM:SS" from the folder name, else the folder's mtime
    rig: str | None
    trajectory: str | None
    loops: int | None
    stop: str | None
    last_rmvdpe_pct: float | None
    complete: bool  # summary.json present and readable


def read_summary(run_dir: str | Path) -> dict[str, Any]:
    """The run's summary.json (a dict with at least ``loops`` and ``stop``)."""
    path = Path(run_dir) / "summary.json"
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise RecordsError(f"{path} does not exist (the run is still going, or it crashed)") \
            from None
    except (OSError, ValueError) as exc:
        raise RecordsError(f"{path} is not readable JSON: {exc}") from None
    if not isinstance(data, dict) or not isinstance(data.get("loops"), list) \
            or not isinstance(data.get("stop"), dict):
        raise RecordsError(f"{path} is not a run summary (needs 'loops' and 'stop')")
    return data


def _started(path: Path) -> str:
    m = RUN_DIR_RE.match(path.name)
    if m:
        t = time.strptime(m.group("time"), "%Y%m%d-%H%M%S")
        return time.strftime("%Y-%m-%d %H:%M:%S", t)
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(path.stat().st_mtime))


def _is_run_dir(path: Path) -> bool:
    return path.is_dir() and (RUN_DIR_RE.match(path.name) is not None
                              or (path / "summary.json").exists()
                              or (path / "run_log.csv").exists())


def list_runs(root: str | Path = "runs") -> list[RunInfo]:
    """Every run folder under ``root``, oldest first."""
    root = Path(root)
    if not root.is_dir():
        raise RecordsError(f"run folder root {root} does not exist")
    out = []
    for path in sorted(p for p in root.iterdir() if _is_run_dir(p)):
        try:
            s = read_summary(path)
        except RecordsError:
            out.append(RunInfo(path, _started(path), None, None, None, None, None, False))
            continue
        last = s.get("last_loop_rmvdpe_pct")
        out.append(RunInfo(path, _started(path), s.get("rig"), s.get("trajectory"),
                           len(s["loops"]), s["stop"].get("reason"),
                           float(last) if last is not None else None, True))
    return sorted(out, key=lambda r: (r.started, r.path.name))


def resolve_run(ref: str, root: str | Path = "runs") -> Path:
    """A run folder from a path, a folder name under ``root``, or ``last`` (the newest)."""
    if ref == "last":
        runs = [r for r in list_runs(root) if r.complete]
        if not runs:
            raise RecordsError(f"no finished run under {root}")
        return runs[-1].path
    for cand in (Path(ref), Path(root) / ref):
        if cand.is_dir():
            return cand
    raise RecordsError(f"run {ref!r} not found (neither a folder nor one under {root})")


# ------------------------------------------------------------------------------- tables


def _rmax(loop: dict[str, Any]) -> float:
    """RMaxVDPE (% of s) from a summary loop: s = 100 MVDPE / RMVDPE."""
    m, r, mx = loop["mvdpe_mm"], loop["rmvdpe_pct"], loop["max_vdpe_mm"]
    return mx * r / m if m and math.isfinite(m) and math.isfinite(r) else math.nan


def loop_table(summary: dict[str, Any]) -> list[dict[str, Any]]:
    """Per-loop rows: loop, MVDPE, RMVDPE, MaxVDPE, RMaxVDPE, MVDPE 3D, model miss (the tip
    against the setpoints given: the MVDPE unless the loop was excited), mode after."""
    return [{"loop": r["loop"], "MVDPE": r["mvdpe_mm"], "RMVDPE": r["rmvdpe_pct"],
             "MaxVDPE": r["max_vdpe_mm"], "RMaxVDPE": _rmax(r), "MVDPE 3D": r["mvdpe_3d_mm"],
             "model miss MVDPE": r.get("model_mvdpe_mm", r["mvdpe_mm"]),
             "mode after": str(r.get("mode_after", "")).lower()
             + (" (excited)" if r.get("excited") else "")} for r in summary["loops"]]


def model_loop(loop: Mapping[str, Any]) -> dict[str, Any]:
    """A summary loop as the model's own figures: for an excited loop (its setpoints moved off
    the path, ``controller.learning.excitation``) MVDPE, MaxVDPE and RMVDPE are the tip against the
    setpoints given (``model_mvdpe_mm``, ``model_max_vdpe_mm``); any other loop as it is."""
    if not loop.get("excited"):
        return dict(loop)
    m = loop["mvdpe_mm"]
    scale = loop["rmvdpe_pct"] / m if m else math.nan  # % of the length per mm
    return dict(loop, mvdpe_mm=loop["model_mvdpe_mm"], max_vdpe_mm=loop["model_max_vdpe_mm"],
                rmvdpe_pct=loop["model_mvdpe_mm"] * scale)


def paper_row(summary: dict[str, Any]) -> dict[str, float]:
    """The paper's first/last-loop columns (Tables 2-5) and the RMVDPE reduction (%)."""
    loops = summary["loops"]
    if not loops:
        return {}
    f, last = model_loop(loops[0]), loops[-1]  # an excited first loop: the model's miss
    red = (100.0 * (f["rmvdpe_pct"] - last["rmvdpe_pct"]) / f["rmvdpe_pct"]
           if f["rmvdpe_pct"] > 0 else math.nan)
    return {"FMVDPE": f["mvdpe_mm"], "FRMVDPE": f["rmvdpe_pct"], "FMaxVDPE": f["max_vdpe_mm"],
            "FRMaxVDPE": _rmax(f), "LMVDPE": last["mvdpe_mm"], "LRMVDPE": last["rmvdpe_pct"],
            "LMaxVDPE": last["max_vdpe_mm"], "LRMaxVDPE": _rmax(last),
            "RMVDPE Reduction": red}


_UNITS = {"MVDPE": "mm", "RMVDPE": "%", "MaxVDPE": "mm", "RMaxVDPE": "%", "MVDPE 3D": "mm",
          "Reduction": "%"}


def _unit(col: str) -> str:
    for key in ("RMaxVDPE", "MaxVDPE", "RMVDPE", "MVDPE 3D", "MVDPE", "Reduction"):
        if col.endswith(key):
            return _UNITS[key]
    return ""


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "nan" if not math.isfinite(v) else (f"{v:.3f}" if abs(v) < 10 else f"{v:.2f}")
    return str(v)


def can_log_line(summary: dict[str, Any], run_dir: Path) -> str | None:
    """One line on the run's ``can.log``: frames by CANopen object, and what the run's capture
    counted (dropped frames mean the log is incomplete); None when there is no CAN log."""
    from firmware_bridge.can_log import can_log_counts

    path = run_dir / "can.log"
    if not path.is_file():
        return None
    c = can_log_counts(path)
    kinds = ", ".join(f"{k} {v}" for k, v in sorted(c.items())
                      if k not in ("total", "tx", "rx", "bad_lines"))
    text = f"can.log: {c['total']} frames ({c['tx']} sent, {c['rx']} received; {kinds})"
    if c["bad_lines"]:
        text += f"; {c['bad_lines']} lines that do not parse"
    cap = summary.get("can_log")
    if isinstance(cap, dict):
        dropped = cap.get("dropped", 0)
        text += ("; complete (no frame dropped)" if dropped == 0 and cap.get("complete", True)
                 else f"; INCOMPLETE: {dropped} frames dropped by the capture")
    return text


def render_markdown(summary: dict[str, Any], run_dir: Path, figures: list[str],
                    can_line: str | None = None) -> str:
    """report.md: the run, the per-loop table, the paper's row, the figures; ``can_line`` from
    :func:`can_log_line`."""
    s = summary
    lines = [f"# Run {run_dir.name}", "",
             f"- rig: {s.get('rig')}; trajectory: {s.get('trajectory')} "
             f"({s.get('points_per_loop')} points per loop, {s.get('loop_period_s')} s per loop)",
             f"- model: {s.get('model')}; learning: {s.get('learning')}; "
             f"lockstep: {s.get('lockstep')}",
             f"- stopped: {s['stop'].get('text', s['stop'].get('reason'))}",
             f"- weights versions adopted: {len(s.get('weights_versions', []))}; learner "
             f"restarts: {s.get('learner_restarts')}; ticks: {s.get('ticks')}; overruns: "
             f"{s.get('overruns')}",
             f"- files: {', '.join(sorted(p.name for p in run_dir.iterdir() if p.is_file()))}"]
    if can_line:
        lines.append(f"- {can_line}")
    lines += ["", "## Error per loop (x-y, the paper's terms)", ""]
    rows = loop_table(s)
    cols = ["loop", "MVDPE", "RMVDPE", "MaxVDPE", "RMaxVDPE", "MVDPE 3D", "mode after"]
    head = [c + (f" ({_unit(c)})" if _unit(c) else "") for c in cols]
    lines += ["| " + " | ".join(head) + " |", "|" + "---:|" * len(cols)]
    lines += ["| " + " | ".join(_fmt(r[c]) for c in cols) + " |" for r in rows]
    row = paper_row(s)
    if row:
        lines += ["", "## First and last loop", "",
                  "| " + " | ".join(f"{k} ({_unit(k)})" for k in row) + " |",
                  "|" + "---:|" * len(row), "| " + " | ".join(_fmt(v) for v in row.values()) +
                  " |"]
    if figures:
        lines += ["", "## Figures", ""] + [f"![{Path(f).stem}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


def write_report(run_dir: str | Path) -> dict[str, Path]:
    """Write report.md and the figures into ``run_dir`` (atomically); returns their paths."""
    from controller.records.figures import error_per_loop_png, tip_path_png

    run_dir = Path(run_dir)
    summary = read_summary(run_dir)
    written: dict[str, Path] = {}
    figures = []
    log_path = run_dir / "run_log.csv"
    if log_path.exists():
        from controller.records.run_log import read_run_log

        path = run_dir / "figures" / "tip_path.png"
        atomic_write_bytes(path, tip_path_png(read_run_log(log_path), summary))
        written["tip_path"] = path
        figures.append("figures/tip_path.png")
    if summary["loops"]:
        path = run_dir / "figures" / "error_per_loop.png"
        atomic_write_bytes(path, error_per_loop_png(summary))
        written["error_per_loop"] = path
        figures.append("figures/error_per_loop.png")
    path = run_dir / "report.md"
    atomic_write_text(path, render_markdown(summary, run_dir, figures,
                                            can_log_line(summary, run_dir)))
    written["report"] = path
    return written


# --------------------------------------------------------------------------------- CLIs


def _console():
    from rich.console import Console

    return Console(width=max(Console().width, 140))


def runs_main(argv: list[str] | None = None) -> int:
    """CLI of ``tdcr runs``: one row per run folder."""
    from rich.table import Table

    p = argparse.ArgumentParser("tdcr runs", description="list the run folders")
    p.add_argument("--dir", default="runs", help="folder of the run folders (default runs)")
    args = p.parse_args(argv)
    try:
        runs = list_runs(args.dir)
    except RecordsError as exc:
        print(f"tdcr runs: {exc}", file=sys.stderr)
        return 2
    t = Table(title=f"runs in {args.dir}")
    t.add_column("run", no_wrap=True)
    for col in ("started", "rig", "trajectory", "loops", "stop", "last RMVDPE %"):
        t.add_column(col, overflow="fold")
    for r in runs:
        t.add_row(r.path.name, r.started, r.rig or "-", r.trajectory or "-",
                  "-" if r.loops is None else str(r.loops),
                  (r.stop or "-").lower() if r.complete else "no summary (running or crashed)",
                  "-" if r.last_rmvdpe_pct is None else f"{r.last_rmvdpe_pct:.3f}")
    _console().print(t)
    return 0


def report_main(argv: list[str] | None = None) -> int:
    """CLI of ``tdcr report RUN``: print the tables, write report.md and the figures."""
    from rich.table import Table

    p = argparse.ArgumentParser("tdcr report", description="a run in the paper's terms")
    p.add_argument("run", help="run folder, its name under --dir, or 'last'")
    p.add_argument("--dir", default="runs", help="folder of the run folders (default runs)")
    args = p.parse_args(argv)
    try:
        run_dir = resolve_run(args.run, args.dir)
        summary = read_summary(run_dir)
        written = write_report(run_dir)
    except RecordsError as exc:
        print(f"tdcr report: {exc}", file=sys.stderr)
        return 2
    c = _console()
    t = Table(title=f"{run_dir.name}: {summary.get('trajectory')}, per loop (x-y)")
    rows = loop_table(summary)
    cols = ["loop", "MVDPE", "RMVDPE", "MaxVDPE", "RMaxVDPE", "MVDPE 3D", "mode after"]
    for col in cols:
        t.add_column(col + (f" {_unit(col)}" if _unit(col) else ""), justify="right")
    for r in rows:
        t.add_row(*(_fmt(r[col]) for col in cols))
    c.print(t)
    row = paper_row(summary)
    if row:
        t2 = Table(title="first and last loop")
        for k in row:
            t2.add_column(f"{k} {_unit(k)}", justify="right")
        t2.add_row(*(_fmt(v) for v in row.values()))
        c.print(t2)
    c.print(f"stopped: {summary['stop'].get('text', summary['stop'].get('reason'))}")
    can_line = can_log_line(summary, run_dir)
    if can_line:
        c.print(can_line)
    for path in written.values():
        c.print(f"wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m tdcr.runs runs|report ...``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["runs"]:
        return runs_main(argv[1:])
    if argv[:1] == ["report"]:
        return report_main(argv[1:])
    print("usage: python -m tdcr.runs runs [--dir D] | report RUN [--dir D]",
          file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
