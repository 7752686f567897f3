"""``report.md`` and its figures for a calibration bundle (matplotlib, Agg backend).

Figures (PNG, in ``figures/``): registration residual per pose (mm), workspace coverage (the
collected tips in frame B over the commanded circles, mm) and the training curves (MAPE %).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from calibration.registration import Registration, axial_note
from calibration.zeroing import ZeroingResult
from controller.records.dataset import Dataset

__all__ = ["figure_coverage", "figure_residuals", "figure_training", "write_report"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def figure_residuals(reg: Registration, limit_mm: float, path: Path) -> Path:
    """Bar chart of each registration pose's residual (mm); rejected poses marked."""
    plt = _plt()
    r = np.array([math.nan if v is None else float(v) for v in reg.residuals_mm])
    fig, ax = plt.subplots(figsize=(7, 3.2))
    k = np.arange(r.size)
    ok = np.isfinite(r)
    ax.bar(k[ok], r[ok], color="tab:blue", label="pose residual")
    for j in reg.rejected_poses:
        ax.axvline(j, color="tab:red", ls=":", lw=1)
    ax.axhline(reg.residual_rms_mm, color="tab:green", lw=1,
               label=f"RMS {reg.residual_rms_mm:.3f} mm")
    ax.axhline(limit_mm, color="tab:red", lw=1, ls="--", label=f"limit {limit_mm:g} mm")
    ax.set_xlabel("pose (0 = straight; red dotted = rejected)")
    ax.set_ylabel("residual (mm)")
    ax.set_title("Tracker-to-base registration: residual per pose")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def figure_coverage(ds: Dataset, path: Path) -> Path:
    """Collected tips (x, y) in B, coloured by circle, over the commanded circles."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    for g in np.unique(ds.group):
        m = ds.group == g
        ax.plot(ds.desired_mm[m, 0], ds.desired_mm[m, 1], "k--", lw=0.6)
        ax.scatter(ds.tip_mm[m, 0], ds.tip_mm[m, 1], s=2, label=f"circle {g + 1}")
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm, frame B)")
    ax.set_ylabel("y (mm, frame B)")
    ax.set_title(f"Workspace coverage: {len(ds)} samples (dashed: commanded)")
    ax.legend(fontsize=7, markerscale=4)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def figure_training(training: dict[str, Any], path: Path) -> Path:
    """Pretraining MAPE and, after full training, train / test MAPE per epoch (log scale)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    train = training.get("train_loss") or []
    test = training.get("test_loss") or []
    if train:
        ax.plot(np.arange(len(train)), train, label="train MAPE")
    if test:
        ax.plot(np.arange(len(test)), test, label="test MAPE")
    if training.get("pretrain_mape_pct") is not None:
        ax.scatter([0], [training["pretrain_mape_pct"]], color="k", zorder=3,
                   label=f"CC pretraining {training['pretrain_mape_pct']:.3f} %")
    ax.set_yscale("log")
    ax.set_xlabel("epoch (0 = after pretraining)")
    ax.set_ylabel("MAPE (%)")
    ax.set_title("Training curves (CCMINN)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _row(*cells: Any) -> str:
    return "| " + " | ".join(str(c) for c in cells) + " |"


def write_report(bdir: Path, *, rig_name: str, zero: ZeroingResult, reg: Registration,
                 limit_mm: float, dataset: Dataset | None, training: dict[str, Any] | None,
                 forward: dict[str, Any] | None, durations: dict[str, float],
                 frame: str = "tracker") -> Path:
    """Write ``figures/*.png`` and ``report.md`` into the bundle directory ``bdir``; ``frame``:
    what the registration maps to the base ("tracker", or "reference": the reference tool's
    frame)."""
    figs = bdir / "figures"
    figs.mkdir(exist_ok=True)
    lines = [f"# Calibration of rig `{rig_name}`", "",
             "Robot time per phase (simulated seconds in lockstep):", "",
             _row("phase", "robot time (s)"), _row("---", "---:")]
    lines += [_row(k, f"{v:.1f}") for k, v in durations.items()]
    lines += ["", "## Tendon zeroing and pretension", "",
              _row("tendon", "taut (mm)", "zero (mm)", "slope (mA/mm)", "current at zero (mA)"),
              _row("---", "---:", "---:", "---:", "---:")]
    for i in range(4):
        lines.append(_row(i + 1, f"{zero.taut_mm[i]:.4f}", f"{zero.zero_mm[i]:.4f}",
                          f"{zero.slope_ma_per_mm[i]:.1f}", f"{zero.current_at_zero_ma[i]:.1f}"))
    lines += ["", f"Pretension offset: {zero.pretension_mm:g} mm of module travel past each "
              "taut point.", "", "## Registration (tracker -> base)" if frame == "tracker"
              else "## Registration (reference tool -> base)", ""]
    if frame != "tracker":
        lines += ["The tip was measured relative to the reference tool fixed to the robot's "
                  "base (`tracker.reference_rom`): T below is that tool's frame, and a moved "
                  "camera does not move the robot's frame.", ""]
    from scipy.spatial.transform import Rotation

    rv = np.degrees(Rotation.from_matrix(reg.R_tb).as_rotvec())
    lines += [f"- t_TB: {', '.join(f'{v:.3f}' for v in reg.t_tb)} mm",
              f"- R_TB rotation vector: {', '.join(f'{v:.4f}' for v in rv)} deg",
              f"- marker offset (tip frame): "
              f"{', '.join(f'{v:.3f}' for v in reg.marker_offset_mm)} mm; x, y fitted, z "
              "given (rig file `tracker.marker_offset_mm[2]`): "
              + axial_note(reg.marker_offset_mm[2], reg.extra.get("circle_bend_rad", [])),
              f"- residual RMS {reg.residual_rms_mm:.3f} mm, max {reg.residual_max_mm:.3f} mm "
              f"(limit {limit_mm:g} mm); rejected poses: {list(reg.rejected_poses) or 'none'}",
              "", "![registration residuals](figures/registration_residuals.png)", ""]
    figure_residuals(reg, limit_mm, figs / "registration_residuals.png")
    if dataset is not None:
        figure_coverage(dataset, figs / "workspace_coverage.png")
        m = dataset.meta
        lines += ["## Data collection", "",
                  f"- {len(dataset)} samples on {len(m.get('groups', []))} circles "
                  f"({m.get('groups')} commanded), {m.get('samples_dropped', 0)} dropped",
                  f"- one sample every {m.get('sample_period_s')} s; tracker smoothed offline "
                  f"(RTS), raw minus smoothed RMS {m.get('raw_minus_smoothed_rms_mm', 0):.3f} mm",
                  "", "![workspace coverage](figures/workspace_coverage.png)", ""]
    if training:
        figure_training(training, figs / "training_curves.png")
        lines += ["## Training", "", f"- model: {training.get('model', 'ccminn')}, "
                  f"mode {training.get('mode')}",
                  f"- CC pretraining (one epoch, 100 samples): MAPE "
                  f"{training.get('pretrain_mape_pct', float('nan')):.3f} %"]
        if training.get("test_loss"):
            lines.append(f"- full training, {len(training['test_loss']) - 1} epochs: train "
                         f"{training['train_loss'][-1]:.4f} %, test "
                         f"{training['test_loss'][-1]:.4f} %")
        lines += ["", "![training curves](figures/training_curves.png)", ""]
    if forward:
        lines += ["## Forward models (test split, mean Euclidean error)", "",
                  _row("model", "error (mm)", "settings"), _row("---", "---:", "---")]
        for name, v in forward.items():
            lines.append(_row(name, f"{v['euclid_mm']:.3f}", v.get("settings", "")))
        lines.append("")
    path = bdir / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
