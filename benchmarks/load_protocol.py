"""The paper's load protocol on the online-learning replica: what sets the loads' LMVDPE.

Duan et al. (2025, sec. 3.2): the model learned in free space learns again with a 50 g payload
hanging from the tip (constant load) or pulled through a fixed pulley (variable load), until a
loop's RMVDPE is below the threshold; that last learning loop's MVDPE is LMVDPE (Tables 4-5).
Here on :func:`benchmarks.online_replica.run_replica` (plant, FTRL learner, no processes): per
trajectory and seed, de novo CCMINN learning in free space until below threshold - band
(0.9 %), then from those weights under each load, a fresh plant, the same rule. Per variant of
the update, the mean LMVDPE (mm) over trajectories and seeds for each load, beside the paper's
and the goal (<= 1.0 mm), and the median update time:

* ``shipped``: the rig's learning settings (FTRL, then ``refine_iterations`` L-BFGS
  iterations on the pool's squared error);
* ``ftrl``: FTRL alone (``refine_iterations = 0``), the paper's update;
* ``refine=N``: N refinement iterations instead of the rig's;
* ``refine-below=G``: refine pools the weights miss by less than G mm (rig: refine_below_mm);
* ``epochs=N``: N FTRL passes per update instead of the rig's;
* ``alpha=A``: FTRL alpha A;
* ``replay``: each update also trains on the previous loop's pool;
* ``oracle``: each FTRL update followed by ``ORACLE_ITERATIONS`` L-BFGS iterations on the
  squared error in float64 (not FTRL, far past the learner's time; it shows what a converged
  fit of each pool would give).

    python -m benchmarks.load_protocol [--json PATH] [--seeds 2] [--variants shipped,oracle]
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

import numpy as np
import torch

from benchmarks.online_replica import calibrate_on_sim, run_replica
from benchmarks.report import machine_info, parser, write_json
from controller.learning.online_training import Trainer
from controller.rig_config import RigConfig, load_rig

__all__ = ["PAPER_LMVDPE_MM", "VARIANTS", "main", "run_variant"]

#: Duan et al. (2025), Tables 4 and 5: mean LMVDPE over the three trajectories (mm)
PAPER_LMVDPE_MM = {"hanging": 1.38, "pulley": 1.48}
GOAL_MM = 1.0
TRAJECTORIES = ("circle", "rectangle", "triangle")
LOADS = ("hanging", "pulley")
MAX_LOOPS = 8
ORACLE_ITERATIONS = 1000
VARIANTS = ("shipped", "ftrl", "refine=300", "epochs=1500", "alpha=3e-3", "replay", "oracle")


def lbfgs_refine(iterations: int) -> Callable[[Trainer, np.ndarray, np.ndarray], None]:
    """A ``run_replica`` refine hook: L-BFGS on the pool's squared length error (float64)."""
    def refine(trainer: Trainer, tips: np.ndarray, lengths: np.ndarray) -> None:
        import copy

        m = copy.deepcopy(trainer.model).double()  # .double() leaves the flat buffer behind
        x = torch.tensor(np.asarray(tips)[:, :2], dtype=torch.float64)
        y = torch.tensor(trainer.targets(lengths), dtype=torch.float64)
        params = [getattr(m, name) for name, _ in m.layout]
        opt = torch.optim.LBFGS(params, lr=1.0, max_iter=iterations, history_size=50,
                                line_search_fn="strong_wolfe", tolerance_grad=1e-14,
                                tolerance_change=1e-16)

        def closure() -> torch.Tensor:
            opt.zero_grad()
            loss = ((m(x) - y) ** 2).mean()
            loss.backward()
            return loss

        opt.step(closure)
        trainer.adopt(torch.cat([p.detach().reshape(-1) for p in params]).float().numpy())

    return refine


#: ``NAME=VALUE`` variants: the rig's learning field each one sets, and the value's type
SETTING_VARIANTS: dict[str, tuple[str, type]] = {
    "refine": ("refine_iterations", int), "refine-below": ("refine_below_mm", float),
    "epochs": ("epochs_per_update", int), "alpha": ("ftrl_alpha", float)}


def _variant(rig: RigConfig, name: str) -> tuple[RigConfig, dict[str, Any]]:
    """The rig and ``run_replica`` keywords of one variant."""
    if name == "shipped":
        return rig, {}
    if name == "ftrl":
        return rig.replace(learning=replace(rig.learning, refine_iterations=0)), {}
    if "=" in name and name.split("=")[0] in SETTING_VARIANTS:
        key, value = name.split("=", 1)
        field, cast = SETTING_VARIANTS[key]
        return rig.replace(learning=replace(rig.learning, **{field: cast(value)})), {}
    if name == "replay":
        return rig, {"replay_pools": 1}
    if name == "oracle":
        return rig, {"refine": lbfgs_refine(ORACLE_ITERATIONS)}
    raise ValueError(f"unknown variant {name!r}: one of {', '.join(VARIANTS)} "
                     "(refine=N, refine-below=G, epochs=N and alpha=A take any value)")


def run_variant(base: RigConfig, name: str, seeds: int, say: Callable[[str], None] = print,
                calibration: Any = None) -> dict[str, Any]:
    """One variant over trajectories x seeds: per load the LMVDPE per case and their mean,
    measured through ``calibration`` (a ``CalibrationResult``; None: the simulator's truth)."""
    rig, kw = _variant(base, name)
    s = base.robot.length_mm
    freeze = base.learning.threshold_pct - base.learning.band_pct
    out: dict[str, Any] = {"cases": [], "update_ms": []}
    for traj in TRAJECTORIES:
        for seed in range(seeds):
            free = run_replica(rig, traj, MAX_LOOPS, seed=seed, freeze_below_pct=freeze,
                               calibration=calibration, **kw)
            row = {"trajectory": traj, "seed": seed,
                   "free_mvdpe_mm": [e * s / 100 for e in free.rmvdpe_pct[:free.switch_loop]]}
            for load in LOADS:
                lrig = rig.replace(plant=replace(rig.plant, payload_g=50.0, payload_mode=load))
                r = run_replica(lrig, traj, MAX_LOOPS, seed=seed, freeze_below_pct=freeze,
                                start_weights=free.final_weights, noise_seed=seed + 10,
                                calibration=calibration, **kw)
                per_loop = [e * s / 100 for e in r.rmvdpe_pct[:r.switch_loop]]
                row[load] = {"mvdpe_mm": per_loop, "switch_loop": r.switch_loop,
                             "lmvdpe_mm": per_loop[-1] if r.switch_loop else None}
                out["update_ms"] += r.update_ms
                say(f"  {name:12} {traj:9} s{seed} {load:7} MVDPE per loop "
                    + " ".join(f"{v:.2f}" for v in per_loop)
                    + ("" if r.switch_loop else " (no switch)"))
            out["cases"].append(row)
    for load in LOADS:
        vals = [c[load]["lmvdpe_mm"] for c in out["cases"]]
        out[f"{load}_lmvdpe_mm"] = (float(np.mean(vals)) if all(v is not None for v in vals)
                                    else None)
    out["update_ms_median"] = float(np.median(out["update_ms"]))
    del out["update_ms"]
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Run the variants, print the table beside the paper, write JSON."""
    ap = parser(__doc__)
    ap.add_argument("--seeds", type=int, default=2, help="seeds 0..N-1 per trajectory")
    ap.add_argument("--variants", default=",".join(VARIANTS),
                    help=f"comma-separated, of {', '.join(VARIANTS)}")
    ap.add_argument("--truth", action="store_true",
                    help="measure with the simulator's truth (true zero and tip) instead of a "
                         "calibration on tdcr sim: comparison only, never for tuning")
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error("--seeds must be >= 1")
    names = [v.strip() for v in args.variants.split(",") if v.strip()]
    base = load_rig()
    try:
        for n in names:
            _variant(base, n)
    except ValueError as exc:
        ap.error(str(exc))
    torch.set_num_threads(1)
    t0 = time.monotonic()
    cal = None if args.truth else calibrate_on_sim()
    results = {n: run_variant(base, n, args.seeds, calibration=cal) for n in names}
    print(f"\nmean LMVDPE (mm) over {len(TRAJECTORIES)} trajectories x {args.seeds} seeds; "
          f"paper {PAPER_LMVDPE_MM['hanging']} / {PAPER_LMVDPE_MM['pulley']}, goal <= {GOAL_MM}")
    print(f"{'variant':14} {'constant':>9} {'variable':>9} {'update ms':>10}")
    for n, r in results.items():
        def fmt(v: float | None) -> str:
            return "-" if v is None else f"{v:.2f}"

        print(f"{n:14} {fmt(r['hanging_lmvdpe_mm']):>9} {fmt(r['pulley_lmvdpe_mm']):>9} "
              f"{r['update_ms_median']:>10.1f}")
    write_json(args.json, {
        "benchmark": "load_protocol", "machine": machine_info(), "seeds": args.seeds,
        "max_loops": MAX_LOOPS, "paper_lmvdpe_mm": PAPER_LMVDPE_MM, "goal_mm": GOAL_MM,
        "measured_with": "truth" if cal is None else "calibrated on tdcr sim",
        "variants": results, "wall_s": time.monotonic() - t0})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
