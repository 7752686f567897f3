"""Figures of a run for ``tdcr report`` (matplotlib, Agg backend, PNG bytes).

* :func:`tip_path_png`: desired vs measured (and filtered) tip path in the x-y plane of frame B,
  mm, from the run log; the first and the last loop are drawn apart when the summary tells the
  loop period.
* :func:`error_per_loop_png`: MVDPE and MaxVDPE (mm) and RMVDPE (%) per loop, from the summary.
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np

__all__ = ["error_per_loop_png", "new_figure", "png_bytes", "tip_path_png"]


def new_figure(width: float = 6.4, height: float = 5.0):
    """A matplotlib Figure on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=100)


def png_bytes(fig) -> bytes:
    """The figure as PNG bytes."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def tip_path_png(log: dict[str, np.ndarray], summary: dict[str, Any]) -> bytes:
    """PNG of the tip path: desired, measured and filtered x-y in mm (frame B)."""
    fig = new_figure()
    ax = fig.add_subplot(1, 1, 1)
    t = log["traj_t_s"]  # the trajectory's clock: loops are whole periods of it
    period = summary.get("loop_period_s")
    n_loops = len(summary.get("loops", []))
    ax.plot(log["desired_x_mm"], log["desired_y_mm"], "k--", lw=1.0, label="desired")
    if period and n_loops >= 2 and len(t):
        t0 = t[0]
        first = t < t0 + period
        last = t >= t0 + (n_loops - 1) * period
        ax.plot(log["measured_x_mm"][first], log["measured_y_mm"][first], ".", ms=2,
                color="tab:red", label="measured, first loop")
        ax.plot(log["measured_x_mm"][last], log["measured_y_mm"][last], ".", ms=2,
                color="tab:blue", label="measured, last loop")
    else:
        ax.plot(log["measured_x_mm"], log["measured_y_mm"], ".", ms=2, color="tab:blue",
                label="measured")
    ax.plot(log["filtered_x_mm"], log["filtered_y_mm"], "-", lw=0.5, color="tab:green",
            alpha=0.6, label="filtered")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (mm, frame B)")
    ax.set_ylabel("y (mm, frame B)")
    ax.set_title(f"tip path: {summary.get('trajectory', '')}")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return png_bytes(fig)


def error_per_loop_png(summary: dict[str, Any]) -> bytes:
    """PNG of MVDPE / MaxVDPE (mm) and RMVDPE (%) per loop."""
    loops = summary["loops"]
    k = np.array([r["loop"] for r in loops])
    fig = new_figure(6.4, 4.0)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(k, [r["mvdpe_mm"] for r in loops], "o-", label="MVDPE")
    ax.plot(k, [r["max_vdpe_mm"] for r in loops], "s--", label="MaxVDPE")
    ax.set_xlabel("loop")
    ax.set_ylabel("error (mm)")
    ax.grid(True, alpha=0.3)
    ax2 = ax.twinx()
    ax2.plot(k, [r["rmvdpe_pct"] for r in loops], "^:", color="tab:gray", label="RMVDPE")
    ax2.set_ylabel("RMVDPE (% of s)")
    lines = ax.get_lines() + ax2.get_lines()
    ax.legend(lines, [ln.get_label() for ln in lines], loc="best", fontsize=8)
    ax.set_title(f"error per loop: {summary.get('trajectory', '')}")
    fig.tight_layout()
    return png_bytes(fig)
