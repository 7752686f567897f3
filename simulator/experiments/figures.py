"""Figures like the paper's Figs. 6-9 from the sessions (matplotlib, PNG).

* :func:`paths_png`: desired against actual (Kalman-filtered, frame B) tip paths in x-y, mm, per
  trajectory: the first and the last learning loop and the open-loop run (Figs. 6b/d, 8b, 9b);
  the FNN's first loop beside the CCMINN's in free space.
* :func:`mvdpe_per_loop_png`: MVDPE (mm) per loop for every repeat (Figs. 6c, 8c, 9c).
* :func:`closed_loop_png`: MVDPE of pure feed-forward against the closed-loop mode.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from controller.atomic_io import atomic_write_bytes
from controller.run_figures import new_figure, png_bytes
from controller.run_log import read_run_log
from simulator.experiments.sessions import SessionResult

__all__ = ["closed_loop_png", "mvdpe_per_loop_png", "paths_png", "write_figures"]

_STYLE = {"first": ("tab:red", "first learning loop"), "last": ("tab:orange", "last learning loop"),
          "open": ("tab:blue", "open-loop run"), "fnn": ("tab:purple", "FNN, last loop"),
          "closed": ("tab:green", "closed loop, last loop")}


def _loop_path(res: SessionResult, index: int) -> tuple[np.ndarray, np.ndarray]:
    """(desired, filtered) x-y (N, 2) mm of loop ``index`` (0-based) of a session's run log."""
    log = read_run_log(res.out / "run_log.csv")
    period = float(res.summary["loop_period_s"])
    t = log["traj_t_s"]  # the trajectory's clock (a learning loop's held start excluded)
    m = (t >= index * period) & (t < (index + 1) * period)
    return (np.column_stack([log["desired_x_mm"][m], log["desired_y_mm"][m]]),
            np.column_stack([log["filtered_x_mm"][m], log["filtered_y_mm"][m]]))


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
    """One panel per trajectory: ``panels[traj]`` = [(role, session)]; role "ccminn" draws the
    session's phases, "fnn" its last loop, "closed" its last loop."""
    fig = new_figure(4.2 * max(1, len(panels)), 4.4)
    for j, (traj, items) in enumerate(panels.items()):
        ax = fig.add_subplot(1, len(panels), j + 1)
        drawn_desired = False
        for role, res in items:
            if res is None or not res.ok or not (res.out / "run_log.csv").exists():
                continue
            phases = _phases(res)
            if role == "fnn":
                phases = {"fnn": phases["last"]} if "last" in phases else {}
            elif role == "closed":
                phases = {"closed": len(res.summary["loops"]) - 1}
            for name, idx in phases.items():
                desired, actual = _loop_path(res, idx)
                if not drawn_desired and len(desired):
                    ax.plot(desired[:, 0], desired[:, 1], "k--", lw=1.0, label="desired")
                    drawn_desired = True
                colour, label = _STYLE[name]
                ax.plot(actual[:, 0], actual[:, 1], "-", lw=0.9, color=colour,
                        label=f"{label} (loop {idx + 1})")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(traj)
        ax.set_xlabel("x (mm, frame B)")
        if j == 0:
            ax.set_ylabel("y (mm, frame B)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=7)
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
                        label=model.upper() if i == 0 else None)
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
    fig.suptitle(title)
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
