"""Closed-loop mode against pure feed-forward, in one process; and the Jacobian's cost.

The harness (:class:`SimBench`) is the control loop's tick without protocols: the simulated
rig (``simulator.rig_sim.SimulatedRig``: drive dynamics, plant, tracker noise, latency and
60 Hz frames) advanced one loop cycle per tick, frames mapped to B with the true registration
(standing in for a calibrated one), the project's ``TipFilter`` and ``SafetyFilter``, the
inverse model for the setpoint, and optionally :class:`controller.loop.feedback.FeedbackCorrector`.
MVDPE of a loop: mean x-y distance between each trajectory point and the filtered tip at the
point's due time, as the loop's quality monitor measures it (``true``: the simulated tip).

Protocol of :func:`compare`: the paper's de novo CCMINN learns online (``Trainer.update`` per
loop on that loop's pool, the rig's FTRL settings) for ``learn_loops`` loops without feedback;
the forward model is an :class:`MLPForward` fitted on the six calibration circles recorded on
the free-space plant (``simulator.datasets.six_circles``); then ``eval_loops`` loops with the
learned weights frozen, pure feed-forward, and ``eval_loops`` more with the corrector, on the
same rig (the same payload).

    python -m benchmarks.feedback --json PATH [--trajectory circle] [--payload-g 50]
                                  [--payload-mode hanging] [--quick]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from benchmarks.report import write_json
from controller.loop.feedback import FeedbackCorrector
from controller.loop.safety import SafetyFilter, Verdict
from controller.loop.tip_filter import Registration, TipFilter
from controller.models.fkm import MLPForward
from controller.rig_config import RigConfig, load_rig
from controller.trajectories import Trajectory, make_trajectory
from simulator.rig_sim import SimulatedRig

__all__ = ["LoopErrors", "SimBench", "compare", "fit_fkm_on_six_circles", "jacobian_cost_us",
           "learned_ccminn", "main", "paper_last_mvdpe_mm", "scripted_inverse"]

#: issue 7's goal for the closed-loop mode (MVDPE, mm)
GOAL_MVDPE_MM = 0.5

Inverse = Callable[[np.ndarray], np.ndarray]  # desired tip (2,) mm -> cable lengths (4,) mm


@dataclass
class LoopErrors:
    """Per loop: MVDPE (mm) against the filtered and the true tip; pairs for the pool."""

    mvdpe_mm: list[float] = field(default_factory=list)
    true_mvdpe_mm: list[float] = field(default_factory=list)
    max_vdpe_mm: list[float] = field(default_factory=list)


class SimBench:
    """The tick of ``ControlLoop`` on an in-process ``SimulatedRig`` (see the module doc)."""

    def __init__(self, rig: RigConfig, traj: Trajectory) -> None:
        self.rig = rig
        self.traj = traj
        self.sim = SimulatedRig(rig)
        self.zero = self.sim.plant.zero_mm.copy()
        self.sim.reset(self.zero)
        self.s = rig.robot.length_mm
        self.dt = 1.0 / rig.loop.rate_hz
        self.steps_per_tick = max(1, round(self.dt / self.sim.step_s))
        R_TB, t_TB = self.sim.tracker.T_tracker_base()
        self.reg = Registration.from_tracker_pose(R_TB, t_TB,
                                                  np.asarray(rig.plant.tracker.marker_offset_mm))
        self.filter = TipFilter.from_rig(rig)
        self.safety = SafetyFilter(rig, zero_mm=self.zero, initial_mm=self.zero)
        self.tick = 0
        self.t0: float | None = None
        self._last_frame = -1
        self._p_B = np.empty(3)
        self._xy = np.empty(2)
        self._cmd = np.empty(4)
        self._lengths = np.empty(4)

    def _sense(self) -> None:
        for _ in range(self.steps_per_tick):
            self.sim.step()
        now = self.sim.t_s
        fr = self.sim.latest_frame()
        if fr is not None and fr.frame_number != self._last_frame:
            self._last_frame = fr.frame_number
            if fr.visible:
                self.reg.tracker_to_base(fr.position_mm, fr.quaternion, out=self._p_B)
                self.filter.fuse(fr.frame_number, self._p_B, now)
            else:
                self.filter.fuse(fr.frame_number, None, now)
        self.filter.predict(now)

    def run(self, inverse: Inverse, loops: int, corrector: FeedbackCorrector | None = None,
            learn: Callable[[np.ndarray, np.ndarray], object] | None = None) -> LoopErrors:
        """Track ``loops`` loops (continuing the trajectory's clock); ``learn(tips (n, 2),
        lengths (n, 4))`` is called with each loop's pool (filtered tip, actual lengths)."""
        traj, n = self.traj, self.traj.n_points
        ticks_per_point = round(traj.sample_period_s / self.dt)
        while self.t0 is None:  # pre-roll: hold until the filter has a frame
            self._sense()
            self.sim.set_targets_mm(self.safety.setpoint)
            if not self.filter.lost:
                self.t0 = self.sim.t_s
                self.tick = 0
        res = LoopErrors()
        d = np.empty(n)
        d_true = np.empty(n)
        tips = np.empty((n, 2))
        lengths = np.empty((n, 4))
        for _ in range(loops):
            for j in range(n):
                for i in range(ticks_per_point):
                    self._sense()
                    if i == 0:  # point j is due now
                        pt = traj.points[j]
                        f = self.filter.position
                        d[j] = np.hypot(pt[0] - f[0], pt[1] - f[1])
                        tt = self.sim.plant.state.tip_mm
                        d_true[j] = np.hypot(pt[0] - tt[0], pt[1] - tt[1])
                        tips[j] = self.filter.fused_position[:2]
                        lengths[j] = self.s + self.zero - self.sim.actuators.positions_mm
                    self._command(inverse, corrector)
                    self.tick += 1
            res.mvdpe_mm.append(float(d.mean()))
            res.true_mvdpe_mm.append(float(d_true.mean()))
            res.max_vdpe_mm.append(float(d.max()))
            if learn is not None:
                learn(tips.copy(), lengths.copy())
        return res

    def _command(self, inverse: Inverse, corrector: FeedbackCorrector | None) -> None:
        t = self.sim.t_s - self.t0  # type: ignore[operator]
        self.traj.position_at(t, out=self._xy)
        out = inverse(self._xy)
        np.subtract(self.zero + self.s, out, out=self._cmd)
        if corrector is not None:
            np.subtract(self.zero + self.s, self.sim.actuators.positions_mm, out=self._lengths)
            age = self.sim.t_s - self.filter.last_accepted_s
            corr = corrector.step(self._xy, self.filter.position, age, self._lengths, t_s=t)
            np.subtract(self._cmd, corr, out=self._cmd)
        verdict = self.safety.apply(self._cmd)
        if corrector is not None and verdict is not Verdict.OK:
            corrector.limited()
        self.sim.set_targets_mm(self.safety.setpoint)


def paper_last_mvdpe_mm(trajectory: str, length_mm: float) -> float:
    """Duan et al. (2025) Table 2, CCMINN's last-loop RMVDPE as mm on a robot of ``length_mm``."""
    from benchmarks.online_replica import PAPER_TABLE2

    return PAPER_TABLE2[trajectory]["LRMVDPE"] / 100.0 * length_mm


def scripted_inverse(model: torch.nn.Module) -> Inverse:
    """Desired tip (2,) -> cable lengths (4,) mm through a torch inverse model."""
    x = torch.zeros((1, 2), dtype=torch.float32)
    xn = x.numpy()

    def inverse(xy: np.ndarray) -> np.ndarray:
        xn[0, 0], xn[0, 1] = xy[0], xy[1]
        with torch.no_grad():
            return model(x).numpy()[0]

    return inverse


def learned_ccminn(rig: RigConfig, bench: SimBench, loops: int, seed: int = 0):
    """The de novo CCMINN learned online on ``bench`` for ``loops`` loops; (model, errors)."""
    from calibration.train import pretrain_de_novo
    from controller.learning.online_training import Trainer, TrainerSpec

    model, _ = pretrain_de_novo(rig, seed)
    trainer = Trainer(TrainerSpec.from_rig(rig, seed=seed), model.get_flat())
    trainer.model.eval()
    errs = bench.run(scripted_inverse(trainer.model), loops,
                     learn=lambda tips, lengths: trainer.update(tips, lengths))
    return trainer.model, errs


def fit_fkm_on_six_circles(rig: RigConfig, samples: int = 1200, epochs: int = 150,
                           hidden: int = 32, seed: int = 0) -> MLPForward:
    """An MLP forward model fitted on the six calibration circles of the free-space plant."""
    from simulator.datasets import six_circles
    from simulator.plant import Plant

    free = rig.replace(plant=_free_space(rig))
    ds = six_circles(Plant(free), free, total=samples, seed=seed)
    return MLPForward(rig.robot.length_mm, hidden, epochs=epochs, seed=seed).fit(
        ds.lengths_mm, ds.tip_mm)


def _free_space(rig: RigConfig):
    import dataclasses

    return dataclasses.replace(rig.plant, payload_g=0.0)


def jacobian_cost_us(fkm: MLPForward, n: int = 20000) -> float:
    """Median of 5 runs of the mean time (us) of one ``jacobian(l, out=)`` call."""
    lengths = np.full(4, fkm.s) + np.array([-3.0, 1.0, 3.0, -1.0])
    out = np.empty((3, 4))
    runs = []
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(n // 5):
            fkm.jacobian(lengths, out)
        runs.append((time.perf_counter() - t) / (n // 5) * 1e6)
    return float(np.median(runs))


def compare(rig: RigConfig, trajectory: str = "circle", learn_loops: int = 6,
            eval_loops: int = 3, loop_period_s: float = 10.0, seed: int = 0,
            fkm: MLPForward | None = None) -> dict:
    """Learned feed-forward without and with feedback on one trajectory (see module doc)."""
    torch.set_num_threads(1)
    traj = make_trajectory(trajectory, loop_period_s=loop_period_s)
    bench = SimBench(rig, traj)
    t0 = time.perf_counter()
    fkm = fkm or fit_fkm_on_six_circles(rig, seed=seed)
    t_fit = time.perf_counter() - t0
    model, learning = learned_ccminn(rig, bench, learn_loops, seed)
    inverse = scripted_inverse(model)
    ff = bench.run(inverse, eval_loops)
    corrector = FeedbackCorrector.from_rig(rig, fkm)
    corrector.repeat_every(bench.traj.loop_period_s)  # as ControlLoop does
    fb = bench.run(inverse, eval_loops, corrector)
    # the first closed-loop loop includes the correction's build-up: the last ones count
    return {
        "trajectory": traj.name, "payload_g": rig.plant.payload_g,
        "payload_mode": rig.plant.payload_mode, "loop_period_s": loop_period_s,
        "learning_mvdpe_mm": learning.mvdpe_mm,
        "feedforward_mvdpe_mm": ff.mvdpe_mm, "feedforward_true_mvdpe_mm": ff.true_mvdpe_mm,
        "feedforward_maxvdpe_mm": ff.max_vdpe_mm,
        "closed_loop_mvdpe_mm": fb.mvdpe_mm, "closed_loop_true_mvdpe_mm": fb.true_mvdpe_mm,
        "closed_loop_maxvdpe_mm": fb.max_vdpe_mm,
        "feedforward_last_mvdpe_mm": ff.mvdpe_mm[-1],
        "closed_loop_last_mvdpe_mm": fb.mvdpe_mm[-1],
        "corrector": dict(corrector.counts), "fkm_fit_s": t_fit,
        "wall_s": time.perf_counter() - t0,
    }


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: print a table beside the goals and write JSON."""
    p = argparse.ArgumentParser("benchmarks.feedback", description=__doc__.splitlines()[0])
    p.add_argument("--json", type=Path, required=True)
    p.add_argument("--trajectory", action="append", help="repeatable (default: all three)")
    p.add_argument("--payload-g", type=float, default=0.0)
    p.add_argument("--payload-mode", default="hanging", choices=("hanging", "pulley"))
    p.add_argument("--quick", action="store_true", help="4 learning loops, 2 evaluation loops")
    a = p.parse_args(argv)
    rig = load_rig(overrides={"plant": {"payload_g": a.payload_g,
                                        "payload_mode": a.payload_mode}})
    names = a.trajectory or ["circle", "rectangle", "triangle"]
    learn, ev = (4, 2) if a.quick else (6, 3)
    fkm = fit_fkm_on_six_circles(rig)
    results = {"jacobian_us_per_call": jacobian_cost_us(fkm), "hidden": fkm.hidden,
               "feedback": {k: getattr(rig.feedback, k) for k in rig.feedback.__dataclass_fields__},
               "trajectories": {}}
    for name in names:
        results["trajectories"][name] = compare(rig, name, learn, ev, fkm=fkm)
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"closed loop vs feed-forward, payload {a.payload_g:g} g "
                    f"({a.payload_mode}); MVDPE of the last loop, mm")
    for col in ("trajectory", "learning (per loop)", "feed-forward", "closed loop",
                "closed loop (true tip)", "goal", "paper's last loop (Table 2)"):
        t.add_column(col, justify="right")
    for name, r in results["trajectories"].items():
        t.add_row(name, ", ".join(f"{v:.2f}" for v in r["learning_mvdpe_mm"]),
                  f"{r['feedforward_last_mvdpe_mm']:.3f}", f"{r['closed_loop_last_mvdpe_mm']:.3f}",
                  f"{r['closed_loop_true_mvdpe_mm'][-1]:.3f}", f"<= {GOAL_MVDPE_MM}",
                  f"{paper_last_mvdpe_mm(name, rig.robot.length_mm):.2f}")
    c = Console()
    c.print(t)
    c.print(f"MLPForward.jacobian: {results['jacobian_us_per_call']:.1f} us per call "
            f"(hidden {fkm.hidden})")
    write_json(a.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
