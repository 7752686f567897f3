"""Online learning on the plant without processes: RMVDPE per loop, per released-tendon target.

A replica of the learning in ``tdcr run`` (Duan et al. 2025, sec. 2.3 / 3.1.1), in one process:
the one-epoch CC-pretrained CCMINN (``calibration.train.pretrain_cc``); per trajectory loop the
model's cable lengths for the loop's points -> module positions (clamped to the safety limits)
-> ``Plant.move_to`` point after point -> measured tip (tracker noise) and encoder lengths ->
one ``Trainer.update`` (the project's FTRL learner, rig defaults) on that pool of one loop.
There is no Kalman filter, drive dynamics or clock: it measures the learning dynamics, fast
(~0.5 s per loop), so that settings can be compared on several trajectories and payloads.

RMVDPE of a loop: mean x-y distance between the desired points and the measured tip at each
point, in percent of the robot length, for the weights the loop ran with (before its update).

    python -m benchmarks.online_replica --json PATH [--loops 15] [--quick]
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from calibration.train import TrainConfig, pretrain_cc
from controller.models import make_inverse_model
from controller.online_training import RELEASED_TARGETS, Trainer, TrainerSpec
from controller.rig_config import RigConfig, load_rig
from controller.trajectories import make_trajectory
from simulator.plant import Plant

__all__ = ["PAPER_TABLE2", "ReplicaResult", "loops_to", "main", "run_replica"]

#: Duan et al. 2025, Table 2 (CCMINN, free space): first and last loop RMVDPE (%)
PAPER_TABLE2 = {
    "circle": {"FRMVDPE": 9.27, "LRMVDPE": 0.57},
    "rectangle": {"FRMVDPE": 11.40, "LRMVDPE": 0.94},
    "triangle": {"FRMVDPE": 9.47, "LRMVDPE": 0.69},
}
#: per-axis tracker noise of the replica's measured tip (mm): half the simulated tracker's
#: 0.25 mm, standing in for the Kalman filter's smoothing
NOISE_MM = 0.125


@dataclass(frozen=True)
class ReplicaResult:
    """RMVDPE (%) of every loop of one replica run, and the learner's verdicts."""

    trajectory: str
    payload_g: float
    released_target: str
    seed: int
    rmvdpe_pct: list[float]
    accepted: list[bool]


def run_replica(rig: RigConfig, trajectory: str = "circle", loops: int = 15, seed: int = 0,
                released_target: str | None = None, noise_mm: float = NOISE_MM
                ) -> ReplicaResult:
    """Learn online for ``loops`` loops of ``trajectory`` on a fresh plant of ``rig``.

    ``released_target`` overrides ``rig.learning.released_target``; everything else (FTRL,
    epochs, batch, limits) is the rig's. Lengths mm, tips in frame B (the plant's).
    """
    if loops < 1:
        raise ValueError(f"loops = {loops} must be >= 1")
    s = rig.robot.length_mm
    torch.manual_seed(seed)
    model = make_inverse_model("ccminn", s, rig.robot.tendon_radius_mm, seed=seed)
    pretrain_cc(model, rig, TrainConfig(seed=seed, batch_size=1, lr=1e-3))
    over = {} if released_target is None else {"released_target": released_target}
    spec = TrainerSpec.from_rig(rig, seed=seed, **over)
    trainer = Trainer(spec, model.get_flat().astype(np.float32))
    plant = Plant(rig)
    rng = np.random.default_rng(seed)
    traj = make_trajectory(trajectory)
    pts = torch.tensor(traj.points, dtype=torch.float32)
    lo, hi = rig.safety.tendon_min_mm, rig.safety.tendon_max_mm
    n = traj.n_points
    tips = np.empty((n, 3))
    lengths = np.empty((n, 4))
    errs: list[float] = []
    accepted: list[bool] = []
    for _ in range(loops):
        with torch.no_grad():
            cmd = trainer.model(pts).numpy().astype(np.float64)
        q = plant.zero_mm + np.clip(s - cmd, lo, hi)  # p = s - l, + = pulled in
        for k in range(n):
            st = plant.move_to(q[k])
            tips[k] = st.tip_mm + rng.normal(0.0, noise_mm, 3)
            lengths[k] = s - (plant.module_mm - plant.zero_mm)
        errs.append(float(np.linalg.norm(tips[:, :2] - traj.points, axis=1).mean() / s * 100))
        accepted.append(trainer.update(tips[:, :2], lengths).accepted)
    return ReplicaResult(trajectory, float(rig.plant.payload_g), spec.released_target, seed,
                         errs, accepted)


def loops_to(rmvdpe_pct: Sequence[float], threshold_pct: float = 1.0) -> int | None:
    """1-based index of the first loop below ``threshold_pct``, None if none is."""
    for i, r in enumerate(rmvdpe_pct):
        if r < threshold_pct:
            return i + 1
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """Run the cases, print a table beside the paper's Table 2, write JSON."""
    ap = argparse.ArgumentParser(prog="python -m benchmarks.online_replica", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, required=True, help="results file to write")
    ap.add_argument("--loops", type=int, default=15)
    ap.add_argument("--seeds", type=int, default=1, help="seeds 0..N-1 per case")
    ap.add_argument("--quick", action="store_true", help="circle only, no payload")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    base = load_rig()
    trajs = ("circle",) if args.quick else ("circle", "rectangle", "triangle")
    payloads = (0.0,) if args.quick else (0.0, 50.0)
    results: list[ReplicaResult] = []
    print(f"{'trajectory':10} {'payload':>7} {'released':>10} {'seed':>4} {'first':>6} "
          f"{'<1% at':>6} {'last5':>6} {'paper F/L':>12}  per loop (%)")
    for traj in trajs:
        for pay in payloads:
            rig = base.replace(plant=replace(base.plant, payload_g=pay))
            for target in RELEASED_TARGETS:
                for seed in range(args.seeds):
                    r = run_replica(rig, traj, args.loops, seed=seed, released_target=target)
                    results.append(r)
                    ref = PAPER_TABLE2[traj]
                    at = loops_to(r.rmvdpe_pct)
                    print(f"{traj:10} {pay:6.0f}g {target:>10} {seed:4d} {r.rmvdpe_pct[0]:6.2f} "
                          f"{at if at else '-':>6} {np.mean(r.rmvdpe_pct[-5:]):6.2f} "
                          f"{ref['FRMVDPE']:5.2f}/{ref['LRMVDPE']:4.2f}  "
                          + " ".join(f"{v:.2f}" for v in r.rmvdpe_pct), flush=True)
    out = {
        "benchmark": "online_replica",
        "loops": args.loops,
        "noise_mm": NOISE_MM,
        "learning": {k: getattr(base.learning, k) for k in
                     ("ftrl_alpha", "ftrl_beta", "ftrl_initial_accum", "ftrl_max_accum",
                      "epochs_per_update", "batch_size", "released_target")},
        "paper_table2": PAPER_TABLE2,
        "cases": [{"trajectory": r.trajectory, "payload_g": r.payload_g,
                   "released_target": r.released_target, "seed": r.seed,
                   "rmvdpe_pct": r.rmvdpe_pct, "accepted": r.accepted,
                   "loops_to_1pct": loops_to(r.rmvdpe_pct),
                   "last5_mean_pct": float(np.mean(r.rmvdpe_pct[-5:]))} for r in results],
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=1))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
