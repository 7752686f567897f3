"""Demos on the simulated rig.

* ``run_learning_demo``: the whole system: ``tdcr sim --lockstep`` in its own process, the
  controller (this process) calibrating the rig, then tracking a trajectory while its learner
  process updates CCMINN online, loop by loop.
* ``run_open_loop_demo``: the baseline the learning starts from: the constant-curvature inverse
  model driven open loop on the simulated plant (no protocols).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from controller.metrics import trajectory_metrics
from controller.records.atomic_io import atomic_write_json
from controller.rig_config import RigConfig, load_rig
from controller.trajectories import make_trajectory
from simulator.plant_figures import cc_module_positions
from simulator.rig_sim import SimulatedRig
from simulator.sim_process import SimProcess
from simulator.truth_log import truth_figures
from tdcr.run import RunOptions, _print_summary, run

__all__ = ["run_learning_demo", "run_open_loop_demo"]


def run_learning_demo(rig_path: str | None, trajectory: str = "circle", loops: int = 8,
                      loop_period_s: float = 10.0, out: Path | None = None) -> dict:
    """Calibrate and run the learning controller on ``tdcr sim --lockstep``; the summary."""
    import tempfile


    rig = load_rig(rig_path)
    out = out or Path(tempfile.mkdtemp(prefix="tdcr-demo-"))
    # the simulator's truth, beside the run folder: the controller never reads it
    truth_path = out.parent / f"{out.name}.truth.csv"
    console = Console()
    console.print("[bold]tdcr demo[/]: starting the emulated rig (tdcr sim --lockstep) ...")
    args = ("--lockstep", "--truth-log", str(truth_path)) + \
        (("--rig", str(rig_path)) if rig_path else ())
    with SimProcess(*args) as sp:
        console.print(f"  drives on {sp.bus}, tracker on {sp.pty}; calibrating, then "
                      f"{loops} loops of the {trajectory} with online learning")
        summary = run(RunOptions(rig=rig, out=out, trajectory=trajectory, loops=loops,
                                 loop_period_s=loop_period_s, calibrate=True, bus=sp.bus,
                                 tracker_port=sp.pty, lockstep=True))
    _print_summary(summary)
    _print_truth(out, truth_path, rig, console)
    console.print(f"run folder: {out}")
    return summary


def _print_truth(out: Path, truth_path: Path, rig: RigConfig, console: Console) -> None:
    """The tracker-measured and the true error per loop; ``truth_figures.json`` in ``out``."""

    fig = truth_figures(out, truth_path, rig)
    atomic_write_json(out / "truth_figures.json", fig)
    table = Table(title="the tracker's view against the truth (the simulator's true tip, "
                        "which the controller never sees)")
    for col in ("loop", "MVDPE mm (tracker)", "true MVDPE mm", "true MaxVDPE mm"):
        table.add_column(col, justify="right")
    for row in fig["loops"]:
        table.add_row(str(row["loop"]), f"{row['mvdpe_mm']:.2f}", f"{row['true_mvdpe_mm']:.2f}",
                      f"{row['true_max_vdpe_mm']:.2f}")
    console.print(table)


def run_open_loop_demo(rig: RigConfig, trajectory: str = "circle", loops: int = 2) -> None:
    """Run ``loops`` loops at the rig's control rate; print per-loop errors (mm, x-y and 3-D)."""
    if loops < 1:
        raise ValueError(f"loops = {loops}: must be >= 1")
    console = Console()
    traj = make_trajectory(trajectory)
    sim = SimulatedRig(rig)
    sim.reset(sim.plant.zero_mm)  # the pretensioned zero (what calibration will find)
    every = max(1, round(1.0 / (rig.loop.rate_hz * sim.step_s)))
    per_point = round(traj.sample_period_s / sim.step_s)
    # settle on the first point before the clock of the trajectory starts
    sim.set_targets_mm(cc_module_positions(sim.plant, traj.points[0]))
    sim.advance(3.0)
    t0 = sim.t_s
    n_total = loops * traj.n_points
    tips = np.empty((n_total, 3))
    xy = np.empty(2)
    console.print(f"[bold]{traj.name}[/]: {traj.n_points} points per loop, "
                  f"{traj.loop_period_s:g} s per loop, CC inverse model open loop on the "
                  f"simulated rig ({rig.name})")
    with Progress(console=console, transient=True) as progress:
        task = progress.add_task("simulating", total=n_total)
        for k in range(n_total):
            for i in range(per_point):
                if i % every == 0:
                    traj.position_at(sim.t_s - t0, out=xy)
                    sim.set_targets_mm(cc_module_positions(sim.plant, xy))
                sim.step()
            tips[k] = sim.plant.state.tip_mm  # simulator truth, at the point's due time
            progress.advance(task)
    desired = np.tile(traj.points, (loops, 1))
    # the tip at the end of point k's interval is compared with point k + 1 (due then)
    desired = np.roll(desired, -1, axis=0)
    m = trajectory_metrics(desired, tips, traj.n_points, rig.robot.length_mm)
    table = Table(title=f"{traj.name}: CC model, open loop")
    for col in ("loop", "MVDPE mm", "RMVDPE %", "MaxVDPE mm", "MVDPE 3-D mm"):
        table.add_column(col, justify="right")
    for i, lm in enumerate(m.loops, 1):
        table.add_row(str(i), f"{lm.mvdpe_mm:.2f}", f"{lm.rmvdpe_pct:.2f}",
                      f"{lm.max_vdpe_mm:.2f}", f"{lm.mvdpe_3d_mm:.2f}")
    console.print(table)
    console.print(f"simulated {sim.t_s:.1f} s at {1 / sim.step_s:g} Hz")
