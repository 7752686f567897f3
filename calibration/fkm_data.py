"""Training pairs for a forward model from a ``tdcr run`` log, and the fit.

The run log (``controller.records.run_log``) has, per tick, the actual module positions p (mm, + =
pulled in, encoders) and the Kalman-filtered tip in B (mm). The loop commands p = zero + s - l
(``ControlLoop._command``), so the cable lengths are l = s + zero - p, with ``zero_mm`` the
calibration's straight pose. A tick is kept when both are finite; every ``every``-th kept tick
is used (neighbouring ticks at 250 Hz carry nearly the same pair).

    from calibration.fkm_data import fit_fkm_from_run_log
    fkm = fit_fkm_from_run_log("runs/X/run_log.csv", s_mm=200.0, zero_mm=calib.zero_mm)
    save_fkm("fkm.safetensors", fkm, D_mm=8.0)

or from the command line, from a run log or from a calibration dataset (``dataset.npz`` of a
bundle: the six circles, which cover the workspace rather than one trajectory's band):

    python -m calibration.fkm_data --run-log runs/X/run_log.csv
        --calibration runs/X/calibration.json --out fkm.safetensors
    python -m calibration.fkm_data --dataset BUNDLE/dataset.npz --out fkm.safetensors
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from controller.models.fkm import MLPForward
from controller.records.run_log import read_run_log

__all__ = ["MIN_PAIRS", "fit_fkm_from_run_log", "fkm_pairs_from_run_log", "main"]

MIN_PAIRS = 50  # fewer pairs cannot constrain a 4 -> h -> h -> 3 network
_ACT = ("act_p1_mm", "act_p2_mm", "act_p3_mm", "act_p4_mm")
_TIP = ("filtered_x_mm", "filtered_y_mm", "filtered_z_mm")


def fkm_pairs_from_run_log(path: str | Path, s_mm: float, zero_mm: np.ndarray, every: int = 5,
                           t_min_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(cable lengths (N, 4) mm, filtered tips (N, 3) mm in B) from a run log.

    ``zero_mm`` (4,): module positions of the straight pose (the run's calibration).
    ``t_min_s``: ticks before this run time are left out (e.g. the move to the first point).
    """
    zero = np.asarray(zero_mm, dtype=float).reshape(-1)
    if zero.shape != (4,) or not np.all(np.isfinite(zero)):
        raise ValueError(f"zero_mm must be 4 finite module positions in mm, got {zero_mm!r}")
    if every < 1:
        raise ValueError(f"every = {every}: must be >= 1")
    data = read_run_log(path)
    p = np.column_stack([data[c] for c in _ACT])
    tip = np.column_stack([data[c] for c in _TIP])
    keep = np.all(np.isfinite(p), axis=1) & np.all(np.isfinite(tip), axis=1)
    keep &= data["t_s"] >= t_min_s
    idx = np.flatnonzero(keep)[::every]
    lengths = float(s_mm) + zero[None, :] - p[idx]
    return lengths, tip[idx]


def fit_fkm_from_run_log(path: str | Path, s_mm: float, zero_mm: np.ndarray, *,
                         hidden: int = 32, epochs: int = 300, every: int = 5,
                         t_min_s: float = 0.0, seed: int = 0) -> MLPForward:
    """An :class:`MLPForward` fitted on the pairs of :func:`fkm_pairs_from_run_log`."""
    lengths, tips = fkm_pairs_from_run_log(path, s_mm, zero_mm, every, t_min_s)
    if lengths.shape[0] < MIN_PAIRS:
        raise ValueError(f"{path}: {lengths.shape[0]} usable ticks (finite encoders and tip) "
                         f"after t = {t_min_s:g} s, every {every}: need at least {MIN_PAIRS}")
    return MLPForward(s_mm, hidden, epochs=epochs, seed=seed).fit(lengths, tips)


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: fit an MLPForward and save it (``controller.models.fkm_file``)."""
    from controller.models.fkm import mean_errors
    from controller.models.fkm_file import save_fkm
    from controller.rig_config import RigConfigError, load_rig

    p = argparse.ArgumentParser("python -m calibration.fkm_data",
                                description="fit a forward model for tdcr run --closed-loop")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--run-log", type=Path, help="run_log.csv of a tdcr run")
    src.add_argument("--dataset", type=Path, help="dataset.npz of a calibration bundle")
    p.add_argument("--calibration", type=Path, help="calibration.json of that run (its zero)")
    p.add_argument("--rig", help="rig file (default: the shipped example rig)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--hidden", type=int, default=32)
    p.add_argument("--epochs", type=int, default=300)
    p.add_argument("--t-min-s", type=float, default=0.0)
    a = p.parse_args(argv)
    try:
        rig = load_rig(a.rig)
        s, D = rig.robot.length_mm, rig.robot.tendon_radius_mm
        if a.run_log is not None:
            if a.calibration is None:
                p.error("--run-log needs --calibration (the zero of that run)")
            from calibration.result import CalibrationResult

            zero = CalibrationResult.load(a.calibration, rig).zero_mm
            lengths, tips = fkm_pairs_from_run_log(a.run_log, s, zero, t_min_s=a.t_min_s)
            source = str(a.run_log)
        else:
            from controller.records.dataset import Dataset

            ds = Dataset.load(a.dataset)
            ds.check_rig(rig)
            lengths, tips, source = ds.lengths_mm, ds.tip_mm, str(a.dataset)
        if lengths.shape[0] < MIN_PAIRS:
            raise ValueError(f"{source}: {lengths.shape[0]} usable pairs, need {MIN_PAIRS}")
        fkm = MLPForward(s, a.hidden, epochs=a.epochs).fit(lengths, tips)
        err = mean_errors(fkm.predict(lengths), tips)["euclid"]
        save_fkm(a.out, fkm, D, extra={"source": source, "pairs": lengths.shape[0],
                                       "fit_euclid_mm": f"{err:.4f}"})
    except (RigConfigError, ValueError, OSError) as exc:
        print(f"fkm_data: {exc}", file=sys.stderr)
        return 2
    print(f"{a.out}: MLPForward {a.hidden} hidden, {lengths.shape[0]} pairs from {source}, "
          f"fit error {err:.3f} mm (mean Euclidean)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
