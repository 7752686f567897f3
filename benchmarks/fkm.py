"""Forward kinematic models (MLP, RBF, constant curvature) on a held-out trajectory.

    python -m benchmarks.fkm [--json PATH] [--dataset PATH] [--quick]

After Melingui et al., Table 2. The learned models are fitted on the six-circle dataset's
training split; their hyperparameters (MLP hidden width; RBF number of centres and width) are
chosen by grid search on its 20 % split (the validation set). The test is a held-out trajectory
the models never saw: a 160 x 100 mm figure-eight (400 points) recorded the same way (encoders +
tracker noise) on a fresh plant. Errors are mean absolute per axis and mean Euclidean, in mm,
against the tracker's measurement (as the paper measures against its robot) and, in
``vs_truth``, against the plant's noise-free tip (the same trajectory recorded without noise).
"""

from __future__ import annotations

import sys
import time
from typing import Any

from benchmarks.convergence import dataset_path
from benchmarks.report import atomic_write_json, machine_info, parser, print_rows

PAPER = {  # Melingui et al., Table 2 (mean Euclidean error per axis, mm) and the text's means
    "cc": {"x": 3.8614, "y": 6.8089, "z": 6.8115, "euclid": 5.82},
    "rbf": {"x": 1.3772, "y": 0.8860, "z": 0.4165, "euclid": 0.89},
    "mlp": {"x": 0.1283, "y": 0.5527, "z": 1.9877, "euclid": 0.88},
}


def _entry(err: dict[str, float]) -> dict[str, Any]:
    return {"mean_err_mm": {k: err[k] for k in ("x", "y", "z")}, "mean_euclid_mm": err["euclid"]}


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; see the module docstring."""
    import torch

    torch.set_num_threads(1)
    from controller.models.fkm import (
        CCForward,
        grid_search_mlp,
        grid_search_rbf,
        mean_errors,
    )
    from controller.records.dataset import Dataset
    from controller.rig_config import load_rig
    from controller.trajectories import figure_eight
    from simulator.datasets import make_plant, record_trajectories

    p = parser(__doc__.split("\n")[0])
    p.add_argument("--dataset", default=None, help="six-circle .npz (recorded if missing)")
    p.add_argument("--quick", action="store_true", help="small grids, short MLP training")
    args = p.parse_args(argv)
    rig = load_rig()
    s, D = rig.robot.length_mm, rig.robot.tendon_radius_mm
    ds = Dataset.load(dataset_path(args.dataset))
    ds.check_rig(rig)
    tr, val = ds.split()
    held = figure_eight(160.0, 100.0, n_points=400).points
    test = record_trajectories(make_plant(rig), rig, [held], seed=11, name="figure-eight")
    truth = record_trajectories(make_plant(rig), rig, [held], seed=11, noise_mm=0.0,
                                name="figure-eight-truth")
    train_xy = (tr.lengths_mm, tr.tip_mm)
    val_xy = (val.lengths_mm, val.tip_mm)
    t0 = time.perf_counter()
    if args.quick:
        rbf = grid_search_rbf(s, train_xy, val_xy, centres=(40, 160), widths=(0.5, 1.0))
        mlp = grid_search_mlp(s, train_xy, val_xy, hidden=(16,), epochs=40)
    else:
        rbf = grid_search_rbf(s, train_xy, val_xy, centres=(10, 20, 40, 80, 160, 320, 640, 1280))
        mlp = grid_search_mlp(s, train_xy, val_xy, hidden=(8, 16, 32), epochs=300)
    fit_s = time.perf_counter() - t0
    models = {"cc": CCForward(s, D), "mlp": mlp.model, "rbf": rbf.model}
    out: dict[str, Any] = {"machine": machine_info(), "dataset": ds.meta,
                           "held_out": "figure-eight 160 x 100 mm, 400 points",
                           "fit_and_grid_s": fit_s, "paper_table2": PAPER}
    for name, m in models.items():
        pred = m.predict(test.lengths_mm)
        out[name] = _entry(mean_errors(pred, test.tip_mm))
        out[name]["vs_truth"] = _entry(mean_errors(pred, truth.tip_mm))
    out["rbf"]["grid"] = {"best": rbf.best, "table": rbf.table}
    out["mlp"]["grid"] = {"best": mlp.best, "table": mlp.table}
    cc_e = out["cc"]["mean_euclid_mm"]
    goals = {f"{n} mean Euclidean <= cc / 3": out[n]["mean_euclid_mm"] <= cc_e / 3
             for n in ("mlp", "rbf")}
    out["goals"] = goals
    rows = []
    for name in ("cc", "rbf", "mlp"):
        e = out[name]
        for ax in ("x", "y", "z"):
            rows.append((f"{name} mean |err| {ax} (mm)", f"{e['mean_err_mm'][ax]:.3f}",
                         f"{PAPER[name][ax]:.4f}", ""))
        rows.append((f"{name} mean Euclidean (mm)", f"{e['mean_euclid_mm']:.3f}",
                     f"{PAPER[name]['euclid']:.2f}", ""))
        rows.append((f"{name} ... vs noise-free tip", f"{e['vs_truth']['mean_euclid_mm']:.3f}",
                     "", ""))
    for label, ok in goals.items():
        rows.append((label, "", "", "yes" if ok else "NO"))
    rows.append(("rbf grid choice", f"P={rbf.best['n_centres']}, sigma={rbf.best['sigma']}",
                 "P=72, sigma=0.5", ""))
    rows.append(("mlp grid choice", f"hidden={mlp.best['hidden']}", "36 neurons", ""))
    print_rows("Forward kinematic models on a held-out figure-eight (paper: Table 2)", rows)
    if args.json:
        atomic_write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
