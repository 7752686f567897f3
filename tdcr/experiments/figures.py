"""Figures like the paper's Figs. 6-9 from the sessions (matplotlib, PNG).

* :func:`paths_png`: tip paths in x-y, mm, frame B, per trajectory: the desired path (the
  trajectory itself, not the excited loops' aimed setpoints), and for the first and the last
  learning loop and the open-loop run (Figs. 6b/d, 8b, 9b; the FNN's last loop beside the
  CCMINN's in free space) the tracker's Kalman-filtered tip (solid) and the simulator's true
  tip (dotted, from the session's truth log); below, each one's distance from the path at
  the trajectory points (the figures MVDPE and MaxVDPE are made of).
* :func:`mvdpe_per_loop_png`: MVDPE (mm) per loop for every repeat (Figs. 6c, 8c, 9c), the
  tracker's (solid) and the true tip's (dotted).
* :func:`closed_loop_png`: MVDPE of pure feed-forward against the closed-loop mode.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from controller.records.atomic_io import atomic_write_bytes
from controller.records.figures import new_figure, png_bytes
from controller.records.run_log import read_run_log
from controller.trajectories import summary_trajectory
from simulator.truth_log import loop_errors_xy, read_truth_log, true_tips_for_run_log
from tdcr.experiments.sessions import SessionResult
from tdcr.experiments.tables import loop_true

__all__ = ["closed_loop_png", "mvdpe_per_loop_png", "paths_png", "write_figures"]

_STYLE = {"first": ("tab:red", "first learning loop"), "last": ("tab:orange", "last learning loop"),
          "open": ("tab:blue", "open-loop run"), "fnn": ("tab:purple", "FNN, last loop"),
          "closed": ("tab:green", "closed loop, last loop")}


@dataclass
class _Run:
    """What a session's path figures need, read once: its run log, the true tip per run-log
    row (None without a truth log), the trajectory's points (P, 2) mm and loop period s."""

    log: dict[str, np.ndarray]
    true_tips: np.ndarray | None
    points: np.ndarray
    period_s: float


def _read_run(res: SessionResult) -> _Run:
    log = read_run_log(res.out / "run_log.csv")
    points = summary_trajectory(res.summary).points
    tips = None
    if res.truth is not None and res.truth_log.exists():  # joined: the truth log is sound
        tips = true_tips_for_run_log(log, read_truth_log(res.truth_log),
                                     float(res.truth["counts_per_mm"]))
    return _Run(log, tips, points, float(res.summary["loop_period_s"]))


def _loop_path(run: _Run, index: int) -> tuple[np.ndarray, np.ndarray | None]:
    """(filtered, true) tip x-y (N, 2) mm of loop ``index`` (0-based) of a session's run log,
    true None without a truth log."""
    t = run.log["traj_t_s"]  # the trajectory's clock (a learning loop's held start excluded)
    m = (t >= index * run.period_s) & (t < (index + 1) * run.period_s)
    filtered = np.column_stack([run.log["filtered_x_mm"][m], run.log["filtered_y_mm"][m]])
    return filtered, None if run.true_tips is None else run.true_tips[m, :2]


def _loop_errors(run: _Run, index: int) -> tuple[np.ndarray, np.ndarray | None]:
    """Per trajectory point of loop ``index``, the filtered and the true tip's x-y distance
    from the point (P,) mm, as the summary's MVDPE samples them."""
    n = index + 1
    f = np.column_stack([run.log["filtered_x_mm"], run.log["filtered_y_mm"]])
    est = loop_errors_xy(run.log, f, run.points, run.period_s, n)[index]
    if run.true_tips is None:
        return est, None
    return est, loop_errors_xy(run.log, run.true_tips[:, :2], run.points, run.period_s, n)[index]


def _phases(res: SessionResult) -> dict[str, int]:
    """Loop indices of the first and last learning loop and the first open-loop loop."""
    loops = res.summary["loops"]
    learn = [i for i, r in enumerate(loops) if r["mode_before"] == "LEARNING"]
    app = [i for i, r in enumerate(loops) if r["mode_before"] == "APPLICATION"]
    out = {}
    if learn:
        out["first"], out["last"] = learn[0], learn[-1]
    if app:
        out["open"] = app[0]
    return out


def paths_png(title: str, panels: Mapping[str, Sequence[tuple[str, SessionResult]]]) -> bytes:
    """One column per trajectory: ``panels[traj]`` = [(role, session)]; role "ccminn" draws
    the session's phases, "fnn" its last loop, "closed" its last loop. Top: the paths; below:
    the distance from the path per trajectory point."""
    from matplotlib.lines import Line2D

    n = max(1, len(panels))
    fig = new_figure(4.6 * n, 7.6)
    grid = fig.add_gridspec(2, n, height_ratios=(2.2, 1.0))
    for j, (traj, items) in enumerate(panels.items()):
        ax = fig.add_subplot(grid[0, j])
        ax_err = fig.add_subplot(grid[1, j])
        drawn_desired = False
        any_true = False
        for role, res in items:
            if res is None or not res.ok or not (res.out / "run_log.csv").exists():
                continue
            phases = _phases(res)
            if role == "fnn":
                phases = {"fnn": phases["last"]} if "last" in phases else {}
            elif role == "closed":
                phases = {"closed": len(res.summary["loops"]) - 1}
            if not phases:
                continue
            run = _read_run(res)
            if not drawn_desired:
                closed = np.vstack([run.points, run.points[:1]])
                ax.plot(closed[:, 0], closed[:, 1], "k--", lw=1.2, zorder=5,
                        label=f"desired path ({res.summary['trajectory']})")
                drawn_desired = True
            for name, idx in phases.items():
                filtered, true = _loop_path(run, idx)
                colour, label = _STYLE[name]
                ax.plot(filtered[:, 0], filtered[:, 1], "-", lw=0.9, color=colour,
                        label=f"{label} (loop {idx + 1})")
                est, true_err = _loop_errors(run, idx)
                k = np.arange(len(est))
                ax_err.plot(k, est, "-", lw=0.9, color=colour)
                if true is not None and true_err is not None:
                    any_true = True
                    ax.plot(true[:, 0], true[:, 1], ":", lw=1.3, color=colour)
                    ax_err.plot(k, true_err, ":", lw=1.3, color=colour)
        handles, _ = ax.get_legend_handles_labels()
        handles += [Line2D([], [], color="grey", ls="-", lw=0.9,
                           label="solid: tracker (Kalman-filtered)")]
        handles += [Line2D([], [], color="grey", ls=":", lw=1.3,
                           label="dotted: true tip (simulator)" if any_true
                           else "no truth log: true tip n/a")]
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(traj)
        ax.set_xlabel("x (mm, frame B)")
        if j == 0:
            ax.set_ylabel("y (mm, frame B)")
            ax_err.set_ylabel("distance from the path (mm)")
        ax.grid(True, alpha=0.3)
        ax.legend(handles=handles, loc="best", fontsize=6.5)
        ax_err.set_xlabel("trajectory point")
        ax_err.set_yscale("log")
        ax_err.grid(True, which="both", alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return png_bytes(fig)


def mvdpe_per_loop_png(title: str,
                       series: Mapping[str, Mapping[str, Sequence[SessionResult]]]) -> bytes:
    """``series[traj][model]`` = the repeats' sessions; MVDPE per loop, one line per repeat."""
    fig = new_figure(4.2 * max(1, len(series)), 3.8)
    colours = {"ccminn": "tab:blue", "fnn": "tab:purple"}
    for j, (traj, models) in enumerate(series.items()):
        ax = fig.add_subplot(1, len(series), j + 1)
        for model, runs in models.items():
            for i, res in enumerate(runs):
                if res is None or not res.ok:
                    continue
                loops = res.summary["loops"]
                k = [r["loop"] for r in loops]
                v = [r["mvdpe_mm"] for r in loops]
                ax.plot(k, v, "o-", ms=3, lw=1.0, color=colours.get(model, "k"), alpha=0.8,
                        label=f"{model.upper()}, tracker" if i == 0 else None)
                true = [np.nan if t is None else t for t in
                        ((loop_true(res.truth, n) or {}).get("true_mvdpe_mm")
                         for n in range(len(loops)))]
                if np.isfinite(true).any():
                    ax.plot(k, true, "x:", ms=4, lw=1.0, color=colours.get(model, "k"),
                            alpha=0.8, label=f"{model.upper()}, true tip" if i == 0 else None)
                app = [r["loop"] for r in loops if r["mode_before"] == "APPLICATION"]
                if app:
                    ax.axvspan(app[0] - 0.5, app[-1] + 0.5, color="tab:green", alpha=0.08)
        ax.set_yscale("log")
        ax.set_title(traj)
        ax.set_xlabel("loop (green: open-loop run)")
        if j == 0:
            ax.set_ylabel("MVDPE (mm)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="best", fontsize=7)
    fig.suptitle(title, fontsize=12 if len(series) > 1 else 8)
    fig.tight_layout()
    return png_bytes(fig)


def closed_loop_png(closed: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> bytes:
    """Bars: MVDPE of feed-forward and closed loop per trajectory and condition."""
    fig = new_figure(8.0, 4.0)
    ax = fig.add_subplot(1, 1, 1)
    labels, ff, cl = [], [], []
    for traj, conds in closed.items():
        for cond, cell in conds.items():
            labels.append(f"{traj}\n{cond.replace('_', ' ')}")
            ff.append(cell.get("feedforward_mvdpe_mm") or np.nan)
            cl.append(cell.get("mvdpe_mm") or np.nan)
    x = np.arange(len(labels))
    ax.bar(x - 0.2, ff, 0.4, label="feed-forward (learned CCMINN)")
    ax.bar(x + 0.2, cl, 0.4, label="closed loop (FKM Jacobian feedback)")
    ax.set_xticks(x, labels, fontsize=7)
    ax.set_ylabel("MVDPE (mm)")
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return png_bytes(fig)


def write_figures(out: Path, done: Mapping[str, Mapping[str, SessionResult]],
                  results: Mapping[str, Any], trajectories: Sequence[str]) -> list[Path]:
    """Write every figure the sessions allow into ``out``; their paths."""
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def save(name: str, data: bytes) -> None:
        path = out / name
        atomic_write_bytes(path, data)
        written.append(path)

    def runs(exp: str, fmt: str, repeats: int = 9) -> list[SessionResult]:
        group = done.get(exp, {})
        return [group[fmt.format(r=r)] for r in range(repeats) if fmt.format(r=r) in group]

    fs = done.get("free-space")
    if fs:
        save("free_space_paths.png", paths_png(
            "free space: CCMINN (repeat 1) and FNN",
            {t: [("ccminn", fs.get(f"{t}-ccminn-r0")), ("fnn", fs.get(f"{t}-fnn-r0"))]
             for t in trajectories}))
        save("free_space_mvdpe_per_loop.png", mvdpe_per_loop_png(
            "free space: MVDPE per loop, CCMINN and FNN, every repeat",
            {t: {m: runs("free-space", f"{t}-{m}-r{{r}}") for m in ("ccminn", "fnn")}
             for t in trajectories}))
    tr = done.get("transfer")
    if tr:
        for src in trajectories:
            panels = {dst: [("ccminn", tr.get(f"{src}-to-{dst}-r0"))]
                      for dst in trajectories if dst != src}
            save(f"transfer_from_{src}_paths.png",
                 paths_png(f"transfer: CCMINN learned on the {src}, open loop", panels))
    for exp in ("constant-load", "variable-load"):
        group = done.get(exp)
        if not group:
            continue
        key = exp.replace("-", "_")
        save(f"{key}_paths.png", paths_png(
            f"{exp.replace('-', ' ')}: CCMINN learning again (repeat 1)",
            {t: [("ccminn", group.get(f"{t}-ccminn-r0"))] for t in trajectories}))
        save(f"{key}_mvdpe_per_loop.png", mvdpe_per_loop_png(
            f"{exp.replace('-', ' ')}: MVDPE per loop, every repeat",
            {t: {"ccminn": runs(exp, f"{t}-ccminn-r{{r}}")} for t in trajectories}))
    if "closed_loop" in results:
        save("closed_loop_mvdpe.png", closed_loop_png(results["closed_loop"]))
        cl = done.get("closed-loop", {})
        save("closed_loop_paths.png", paths_png(
            "closed loop, free space (repeat 1)",
            {t: [("closed", cl.get(f"free_space-{t}-r0"))] for t in trajectories}))
    return written
