"""Is the marker's offset along the tip axis observable from registration poses at several bends?

    python -m benchmarks.marker_axial [--variants NAME ...] [--bends 0.6,1.2 ...] [--json PATH]

The registration (``calibration.registration``) cannot tell the axial offset o_z from the base
origin when each circle's radius r and height z are free. Under constant curvature they are not:
r = s (1 - cos b) / b, z = s sin b / b for a bend b (from the marker's orientation), while the
offset moves the marker by o_z (sin b, cos b - 1) relative to the straight pose. So the fitted
circles at one or more bends give (o_z, s) by linear least squares
(``cc_axial_estimate``). This benchmark drives the simulator's plant (quasi-static, no actuator
dynamics, the tracker model with its noise) through ``collect_registration_poses`` at the given
bends, fits the registration with the drawing's 10.0 mm, then the constant-curvature estimate,
and compares with the hidden truth: the o_z error, the fitted length, the constant-curvature
residual, and the true tip error at bend 0.62 rad (``tdcr.sim_check.tip_errors_at_bend``)
with the drawing's value and with the estimate. Plant variants change gravity, friction and the
backbone's diameter. ``--length`` gives the fit a wrong nominal length (the robot is 200 mm).
Reads the rig's ``[plant]`` section: a truth-reporting benchmark.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.report import write_json
from calibration.pose_sweep import collect_registration_poses
from calibration.registration import PoseObservation, Registration, fit_registration
from controller.rig_config import RigConfig, load_rig
from tdcr.sim_check import tip_errors_at_bend

NOMINAL_AXIAL_MM = 10.0  # the drawing's value (the rig file's)

VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},
    "gravity off": {"gravity_m_s2": 0.0},
    "no gravity, no friction": {"gravity_m_s2": 0.0, "friction_coeff": 0.0,
                                "sheath_friction_coeff": 0.0},
    "friction 0.05": {"friction_coeff": 0.05},
    "friction 0.25": {"friction_coeff": 0.25},
    "backbone 1.2 mm": {"backbone_diameter_mm": 1.2},
    "backbone 1.8 mm": {"backbone_diameter_mm": 1.8},
}


class PlantIO:
    """The part of ``calibration.rig_io.RigIO`` the pose sweep uses, on a ``Plant`` directly:
    each tick moves the plant to the targets (quasi-static), the tracker model samples it."""

    def __init__(self, rig: RigConfig, plant: Any, noise_mm: float, seed: int) -> None:
        from simulator.tracker_model import TrackerModel

        self.plant = plant
        self.cycle_s = 1.0 / rig.loop.rate_hz
        self.ticks = 0
        params = dataclasses.replace(rig.plant.tracker, noise_mm=noise_mm, seed=seed)
        self.tracker = TrackerModel(params, rig.tracker.frame_rate_hz)
        self.targets_mm = plant.module_mm
        self.frames: list[Any] = []
        self._last: int | None = None
        self._sample()

    def _sample(self) -> None:
        t = self.ticks * self.cycle_s
        self.tracker.update(t, self.plant.state.tip_mm, self.plant.state.tip_R)
        f = self.tracker.latest(t)
        if f is not None and f.frame_number != self._last:
            self._last = f.frame_number
            self.frames.append(f)

    def tick(self, targets_mm: Any = None) -> None:
        """One cycle (None: hold)."""
        if targets_mm is not None:
            self.targets_mm = np.asarray(targets_mm, float).copy()
            self.plant.move_to(self.targets_mm)
        self.ticks += 1
        self._sample()

    def hold(self, seconds: float) -> None:
        """Hold for ``seconds`` of robot time."""
        for _ in range(max(1, round(seconds / self.cycle_s))):
            self.tick(None)

    def move_to(self, targets_mm: Any, speed_mm_s: float = 5.0, settle_ticks: int = 25) -> None:
        """Ramp to ``targets_mm`` (4,) mm, the fastest module at ``speed_mm_s``."""
        goal = np.asarray(targets_mm, float)
        start = self.targets_mm.copy()
        steps = max(1, math.ceil(float(np.max(np.abs(goal - start))) / (speed_mm_s * self.cycle_s)))
        for k in range(1, steps + 1):
            self.tick(start + (goal - start) * k / steps)
        for _ in range(settle_ticks):
            self.tick(None)

    def clear_frames(self) -> None:
        """Collect frames from now."""
        self.frames = []

    def run_while_holding(self, fn: Any) -> Any:
        """Run ``fn`` (no drives to keep alive here)."""
        return fn()


def variant_rig(**plant_kw: Any) -> RigConfig:
    """The shipped rig with ``[plant]`` fields replaced."""
    rig = load_rig()
    return dataclasses.replace(rig, plant=dataclasses.replace(rig.plant, **plant_kw))


def collect(rig: RigConfig, bends: tuple[float, ...], noise_mm: float, seed: int
            ) -> list[PoseObservation]:
    """Straight pose + the sweep at every bend (circle index = its position in ``bends``)."""
    from simulator.plant import Plant

    plant = Plant(rig)
    plant.reset()
    io = PlantIO(rig, plant, noise_mm, seed)
    obs: list[PoseObservation] = []
    for j, b in enumerate(bends):
        o = collect_registration_poses(io, plant.zero_mm, rig.robot.tendon_radius_mm,  # type: ignore[arg-type]
                                       bend_rad=b)
        obs += o[:1] if j == 0 else []
        obs += [dataclasses.replace(x, circle=j) for x in o[1:]]
    return obs


def cc_axial_estimate(reg: Registration, length_mm: float, fit_length: bool = True
                      ) -> tuple[float, float, float]:
    """(o_z, s, RMS residual) mm from the fitted circles under constant curvature.

    The fit's circles at its axial offset o0 and length s0 satisfy, for the true (o_z, s):
    r = (o_z - o0) sin b + s f(b), z - s0 = (o_z - o0)(cos b - 1) + s (g(b) - 1), with
    f = (1 - cos b) / b, g = sin b / b (the origin moves with s: the straight pose stays)."""
    r = np.asarray(reg.circle_radius_mm)
    z = np.asarray(reg.circle_z_mm)
    b = np.asarray(reg.extra["circle_bend_rad"])
    f, g = (1 - np.cos(b)) / b, np.sin(b) / b
    A = np.concatenate([np.column_stack([np.sin(b), f]), np.column_stack([np.cos(b) - 1, g - 1])])
    y = np.concatenate([r, z - length_mm])
    if fit_length:
        sol = np.linalg.lstsq(A, y, rcond=None)[0]
    else:
        sol = np.array([np.linalg.lstsq(A[:, :1], y - A[:, 1] * length_mm, rcond=None)[0][0],
                        length_mm])
    res = y - A @ sol
    return reg.marker_offset_mm[2] + float(sol[0]), float(sol[1]), float(np.sqrt(np.mean(res**2)))


def run_variant(name: str, bends: tuple[float, ...], lengths: tuple[float, ...],
                noise_mm: float, seed: int) -> list[dict[str, Any]]:
    """Rows of the table for one plant variant and one set of bends."""
    rig = variant_rig(**VARIANTS[name])
    true_oz = rig.plant.tracker.marker_offset_mm[2]
    obs = collect(rig, bends, noise_mm, seed)
    rows = []
    for s0 in lengths:
        reg = fit_registration(obs, s0, NOMINAL_AXIAL_MM)
        nominal = tip_errors_at_bend(rig, reg)
        for fit_length in (True, False):
            oz, s, res = cc_axial_estimate(reg, s0, fit_length)
            est = fit_registration(obs, s, oz)
            tip = tip_errors_at_bend(rig, est)
            rows.append({"variant": name, "bends": list(bends), "nominal_length_mm": s0,
                         "length_fitted": fit_length, "axial_mm": oz,
                         "axial_error_mm": oz - true_oz, "length_mm": s, "cc_residual_mm": res,
                         "fitted_bends_rad": reg.extra["circle_bend_rad"],
                         "tip_error_xy_nominal_mm": nominal[0], "tip_error_nominal_mm": nominal[1],
                         "tip_error_xy_mm": tip[0], "tip_error_mm": tip[1]})
    return rows


def main(argv: list[str] | None = None) -> int:
    """CLI: the table, optionally as JSON."""
    p = argparse.ArgumentParser("python -m benchmarks.marker_axial", description=__doc__)
    p.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--bends", nargs="*", default=["1.2", "0.6,1.2", "0.6,0.9,1.2"],
                   help="commanded bend sets (rad), comma separated")
    p.add_argument("--length", type=float, nargs="*", default=[200.0],
                   help="nominal lengths the fit is given (mm)")
    p.add_argument("--noise-mm", type=float, default=0.0, help="tracker noise (0: the bias)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--json", type=Path)
    args = p.parse_args(argv)
    rows: list[dict[str, Any]] = []
    print(f"{'variant':24s} {'bends':14s} {'s0':>5s} {'s fit':>5s} {'o_z err':>8s} {'s':>7s} "
          f"{'cc res':>6s} {'tip xy nom':>10s} {'tip xy cc':>9s}")
    for name in args.variants:
        for spec in args.bends:
            bends = tuple(float(v) for v in spec.split(","))
            for r in run_variant(name, bends, tuple(args.length), args.noise_mm, args.seed):
                rows.append(r)
                print(f"{name:24s} {spec:14s} {r['nominal_length_mm']:5.0f} "
                      f"{'yes' if r['length_fitted'] else 'no':>5s} {r['axial_error_mm']:+8.3f} "
                      f"{r['length_mm']:7.2f} {r['cc_residual_mm']:6.3f} "
                      f"{r['tip_error_xy_nominal_mm']:10.3f} {r['tip_error_xy_mm']:9.3f}",
                      flush=True)
    write_json(args.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
