"""Offline training convergence of CCMINN and the FNN: the figures of Duan et al., Table 1.

    python -m benchmarks.convergence [--json PATH] [--seeds 5] [--epochs 300] [--dataset PATH]

Records the six-circle dataset from the simulator (or loads ``--dataset``; recorded into it when
the file does not exist), trains both models with the same optimiser, batch and schedule
(``calibration.train.TrainConfig``) over several seeds (initial weights and batch order; the
80/20 split is the dataset's), and reports per model the median over seeds of:

* ``initial_loss``: test MAPE (%) before training; ``final_loss``: after the last epoch
* ``epochs_to_1pct`` / ``epochs_to_0_5pct``: first epoch whose test MAPE is <= 1 % / 0.5 %
* ``rate_099_022``: (0.99 - 0.22) / (epochs from the first <= 0.99 % to the first <= 0.22 %),
  %/epoch (the paper's convergence rate); null when a seed never reaches 0.22 %
* the same three at sub-epoch resolution (``*_fine``): in the first 10 epochs the test loss is
  sampled 10 times per epoch, because on simulated data both nets pass 1 % within 1-2 epochs

Losses are on the held-out 20 % (the paper plots one loss curve; on simulated data the training
and test curves nearly coincide, both are in the JSON).
"""

from __future__ import annotations

import math
import os
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.report import atomic_write_json, machine_info, parser, print_rows

PAPER = {  # Duan et al. 2025, Table 1 (real data)
    "ccminn": {"initial_loss": 1.28, "final_loss": 0.12, "epochs_to_1pct": 6,
               "epochs_to_0_5pct": 43, "rate_099_022": 0.013},
    "fnn": {"initial_loss": 99.52, "final_loss": 0.22, "epochs_to_1pct": 13,
            "epochs_to_0_5pct": 245, "rate_099_022": 0.003},
}
METRICS = ("initial_loss", "final_loss", "epochs_to_1pct", "epochs_to_0_5pct", "rate_099_022")
FINE_METRICS = ("epochs_to_1pct_fine", "epochs_to_0_5pct_fine", "rate_099_022_fine")
FINE_EPOCHS = 10  # the test loss is sampled EVALS_PER_EPOCH times per epoch in these epochs
EVALS_PER_EPOCH = 10


def first_epoch_at_or_below(curve: list[float], level: float) -> int | None:
    """First index e (epoch count, 0 = before training) with curve[e] <= level, else None."""
    for e, v in enumerate(curve):
        if v <= level:
            return e
    return None


def curve_metrics(curve: list[float]) -> dict[str, float | None]:
    """Table 1's metrics of one test-loss curve (percent; index = epochs trained)."""
    e099 = first_epoch_at_or_below(curve, 0.99)
    e022 = first_epoch_at_or_below(curve, 0.22)
    rate = None
    if e099 is not None and e022 is not None:
        rate = (0.99 - 0.22) / max(e022 - e099, 1)
    return {"initial_loss": curve[0], "final_loss": curve[-1],
            "epochs_to_1pct": first_epoch_at_or_below(curve, 1.0),
            "epochs_to_0_5pct": first_epoch_at_or_below(curve, 0.5),
            "rate_099_022": rate}


def fine_metrics(fine: list[tuple[float, float]], curve: list[float]) -> dict[str, float | None]:
    """The epoch metrics at sub-epoch resolution (``History.fine``; whole epochs after it)."""
    def crossing(level: float) -> float | None:
        for e, v in fine:
            if v <= level:
                return e
        e = first_epoch_at_or_below(curve, level)
        return None if e is None else float(e)

    e099, e022 = crossing(0.99), crossing(0.22)
    rate = None
    if e099 is not None and e022 is not None and e022 > e099:
        rate = (0.99 - 0.22) / (e022 - e099)
    return {"epochs_to_1pct_fine": crossing(1.0), "epochs_to_0_5pct_fine": crossing(0.5),
            "rate_099_022_fine": rate}


def median_or_none(values: list[float | None]) -> float | None:
    """Median over seeds, counting a never-reached level as infinite (None if the median is)."""
    vals = [math.inf if v is None else float(v) for v in values]
    m = statistics.median(vals)
    return None if math.isinf(m) else m


def _run(args: tuple[str, int, str, int, int, float]) -> dict[str, Any]:
    """One training run in a worker process: (model, seed, dataset path, epochs, batch, lr)."""
    import torch

    torch.set_num_threads(1)
    from calibration.train import TrainConfig, train
    from controller.models import make_inverse_model
    from controller.records.dataset import Dataset

    name, seed, path, epochs, batch, lr = args
    ds = Dataset.load(path)
    tr, te = ds.split()
    model = make_inverse_model(name, ds.meta["s_mm"], ds.meta["D_mm"], seed=seed)
    cfg = TrainConfig(epochs=epochs, batch_size=batch, lr=lr, seed=seed)
    t0 = time.perf_counter()
    hist = train(model, tr, te, cfg, progress=False, fine_epochs=FINE_EPOCHS,
                 evals_per_epoch=EVALS_PER_EPOCH)
    return {"model": name, "seed": seed, "test_loss": hist.test_loss, "fine": hist.fine,
            "train_loss": hist.train_loss, "seconds": time.perf_counter() - t0,
            "config": hist.config}


def dataset_path(arg: str | None) -> Path:
    """The dataset file: ``arg`` (recorded there if missing) or a fresh recording in /tmp."""
    from controller.rig_config import load_rig
    from simulator.datasets import make_plant, six_circles

    path = Path(arg) if arg else Path(f"/tmp/tdcr-six-circles-{os.getpid()}.npz")
    if not path.exists():
        rig = load_rig()
        t0 = time.perf_counter()
        six_circles(make_plant(rig), rig, seed=0).save(path)
        print(f"recorded {path} in {time.perf_counter() - t0:.1f} s")
    return path


def _fmt(v: float | None, digits: int = 3) -> str:
    if v is None:
        return "not reached"
    return f"{v:.{digits}f}" if isinstance(v, float) and not float(v).is_integer() else f"{v:g}"


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; see the module docstring."""
    from calibration.train import TrainConfig

    p = parser(__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--epochs", type=int, default=300)
    p.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    p.add_argument("--lr", type=float, default=TrainConfig.lr)
    p.add_argument("--dataset", default=None, help="six-circle .npz (recorded if missing)")
    p.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1))
    args = p.parse_args(argv)
    if args.seeds < 1 or args.epochs < 1:
        p.error("--seeds and --epochs must be >= 1")
    path = dataset_path(args.dataset)
    jobs = [(name, seed, str(path), args.epochs, args.batch_size, args.lr)
            for name in ("ccminn", "fnn") for seed in range(args.seeds)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=get_context("spawn")) as ex:
        runs = []
        for r in ex.map(_run, jobs):
            runs.append(r)
            print(f"  {r['model']:6s} seed {r['seed']}: test MAPE {r['test_loss'][0]:.2f} % -> "
                  f"{r['test_loss'][-1]:.4f} % ({r['seconds']:.0f} s)", flush=True)
    out: dict[str, Any] = {"machine": machine_info(), "dataset": str(path),
                           "seeds": args.seeds, "epochs": args.epochs,
                           "config": runs[0]["config"], "loss": "test MAPE, percent",
                           "paper_table1": PAPER, "wall_s": time.perf_counter() - t0}
    for name in ("ccminn", "fnn"):
        mine = [r for r in runs if r["model"] == name]
        per_seed = [{**curve_metrics(r["test_loss"]), **fine_metrics(r["fine"], r["test_loss"])}
                    for r in mine]
        out[name] = {m: median_or_none([ps[m] for ps in per_seed])
                     for m in (*METRICS, *FINE_METRICS)}
        out[name]["per_seed"] = per_seed
        out[name]["test_curve_median"] = np.median([r["test_loss"] for r in mine],
                                                   axis=0).tolist()
        out[name]["train_curve_median"] = np.median([r["train_loss"] for r in mine],
                                                    axis=0).tolist()
    c, f = out["ccminn"], out["fnn"]
    rows = []
    for m in METRICS:
        for name in ("ccminn", "fnn"):
            rows.append((f"{name} {m}", _fmt(out[name][m], 4), f"{PAPER[name][m]:g}", ""))
    goals = _goals(c, f)
    for m in FINE_METRICS:
        for name in ("ccminn", "fnn"):
            rows.append((f"{name} {m}", _fmt(out[name][m], 4), "", ""))
    for label, ok in goals.items():
        rows.append((label, "", "", "yes" if ok else "NO"))
    out["goals"] = goals
    print_rows(f"Offline training, median of {args.seeds} seeds, {args.epochs} epochs "
               f"(paper: Table 1)", rows)
    if args.json:
        atomic_write_json(args.json, out)
    return 0


def _goals(c: dict[str, Any], f: dict[str, Any]) -> dict[str, bool]:
    def le(a: float | None, b: float | None) -> bool:
        return a is not None and (b is None or a <= b)

    return {
        "ccminn 1 % within 6 epochs": le(c["epochs_to_1pct"], 6),
        "ccminn 0.5 % within 43 epochs": le(c["epochs_to_0_5pct"], 43),
        "ccminn <= half the fnn's epochs to 1 %":
            le(c["epochs_to_1pct"], None if f["epochs_to_1pct"] is None
               else 0.5 * f["epochs_to_1pct"]),
        "ccminn <= half the fnn's epochs to 0.5 %":
            le(c["epochs_to_0_5pct"], None if f["epochs_to_0_5pct"] is None
               else 0.5 * f["epochs_to_0_5pct"]),
        "ccminn final MAPE <= 0.12 %": le(c["final_loss"], 0.12),
    }


if __name__ == "__main__":
    sys.exit(main())
