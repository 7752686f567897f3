"""The whole calibration routine on ``tdcr sim --lockstep`` against the simulator's hidden truth.

    python -m benchmarks.calibration --json PATH [--samples 4025] [--train full]

A rig file is made from the shipped one with hidden tendon slack, registration and marker offset
that differ from the defaults; the controller is told the shipped along-axis marker offset
(10.0 mm, the mount's drawing) against the true 11.2 mm: not observable, so
``marker_axial_error_mm`` stays -1.2 and ``tip_error_xy_mm_at_bend`` / ``tip_error_mm_at_bend``
give the true tip error it leaves (with the registration's own) at bend 0.62 rad; the
simulator runs in its own process, ``calibrate`` (pre-flight, zeroing, registration, the six
circles, training, bundle) runs here over the cross-process CAN bus and the tracker pty. The
recovered values are compared with the rig file's ``[plant]`` values
(``tdcr.sim_check.truth_errors``); the bundle is then loaded back (``load_bundle``).
``duration_s`` is robot time: simulated seconds while the drives were enabled.

Extra figure: ``dataset_tip_error_mm``, the collected (smoothed) tips against the simulator's
plant replayed offline through the recorded encoder positions (an upper bound: the replay has
no actuator dynamics), beside the raw tracker noise.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.report import write_json
from calibration.bundle import load_bundle
from calibration.calibrate import CalibrateOptions, calibrate
from controller.records.dataset import Dataset
from controller.rig_config import default_rig_path, load_rig
from controller.trajectories import SIX_CIRCLE_SAMPLES
from tdcr.sim_check import truth_errors

HIDDEN = {
    # the rig file keeps the drawing's axial offset (10.0 mm; the example rig's is touched off)
    "marker_offset_mm = [0.0, 0.0, 11.1]": "marker_offset_mm = [0.0, 0.0, 10.0]",
    "tendon_slack_mm = [0.0, 0.0, 0.0, 0.0]": "tendon_slack_mm = [1.1, 0.4, -0.2, 0.7]",
    "base_in_tracker_mm = [35.0, -20.0, -1200.0]": "base_in_tracker_mm = [80.0, -35.0, -1250.0]",
    "base_in_tracker_rotvec = [0.05, -0.03, 0.2]": "base_in_tracker_rotvec = [-0.1, 0.15, 0.9]",
    # the rig file keeps the drawing's axial offset (10.0 mm) against the true 11.2 mm
    "marker_offset_mm = [0.8, -0.5, 11.2]": "marker_offset_mm = [-1.2, 0.9, 11.2]",
}

# the base origin's error along B's z is the length's and the axial offset's (neither is
# observable; tdcr.sim_check): the 0.3 mm goal is on its part across B's z
GOALS = {"registration_lateral_error_mm": ("<", 0.3), "registration_error_deg": ("<", 0.1),
         "marker_offset_xy_error_mm": ("<", 0.3), "pretension_error_mm": ("<", 0.05),
         "duration_s": ("<", 15 * 60.0)}


def hidden_rig_file(folder: Path) -> Path:
    """The shipped rig with the hidden values above; returns its path."""
    text = default_rig_path().read_text()
    for old, new in HIDDEN.items():
        if old not in text:
            raise SystemExit(f"the shipped rig file no longer holds {old!r}")
        text = text.replace(old, new)
    path = folder / "rig.toml"
    path.write_text(text)
    return path


def _replay_error(rig: Any, ds: Dataset) -> float:
    from simulator.plant import Plant

    plant = Plant(rig)
    plant.reset()
    tips = np.array([plant.move_to(q).tip_mm.copy() for q in ds.module_mm])
    return float(np.mean(np.linalg.norm(tips - ds.tip_mm, axis=1)))


def run(samples: int, train: str, epochs: int) -> dict[str, Any]:
    """One calibration on the simulator; the figures as a dict."""
    from simulator.sim_process import SimProcess

    with tempfile.TemporaryDirectory(prefix="tdcr-bench-calib-") as tmp:
        folder = Path(tmp)
        path = hidden_rig_file(folder)
        rig = load_rig(path)
        with SimProcess("--lockstep", "--rig", str(path)) as sp:
            summary = calibrate(CalibrateOptions(
                rig=rig, rig_path=path, out=folder / "out", bus=sp.bus,
                tracker_port=sp.pty, lockstep=True, samples=samples, train=train,
                epochs=epochs, progress=False))
        bundle = load_bundle(folder / "out", rig)
        out: dict[str, Any] = truth_errors(rig, bundle.calibration.zeroing,
                                           bundle.calibration.registration)
        out["duration_s"] = summary["robot_time_s"]
        out["phases_s"] = summary["phases_s"]
        out["wall_s"] = summary["wall_s"]
        out["samples"] = summary["samples"]
        if bundle.dataset_path is not None:
            ds = Dataset.load(bundle.dataset_path)
            out["dataset_tip_error_mm"] = _replay_error(rig, ds)
            out["raw_minus_smoothed_rms_mm"] = ds.meta["raw_minus_smoothed_rms_mm"]
        tr = summary.get("training") or {}
        out["pretrain_mape_pct"] = tr.get("pretrain_mape_pct")
        if tr.get("test_loss"):
            out["final_test_mape_pct"] = tr["test_loss"][-1]
            out["epochs"] = len(tr["test_loss"]) - 1
        if summary.get("forward_models"):
            out["forward_models_euclid_mm"] = {k: v["euclid_mm"] for k, v in
                                               summary["forward_models"].items()}
        out["bundle_files"] = sorted(bundle.manifest["files"])
    return out


def main(argv: list[str] | None = None) -> int:
    """CLI: run, print the table beside the goals, write JSON."""
    p = argparse.ArgumentParser("python -m benchmarks.calibration", description=__doc__)
    p.add_argument("--json", type=Path, help="write the figures here")
    p.add_argument("--samples", type=int, default=SIX_CIRCLE_SAMPLES)
    p.add_argument("--train", default="full", choices=("none", "pretrain", "full"))
    p.add_argument("--epochs", type=int, default=100)
    args = p.parse_args(argv)
    t0 = time.monotonic()
    res = run(args.samples, args.train, args.epochs)
    res["benchmark_wall_s"] = time.monotonic() - t0
    print(f"{'figure':28s} {'measured':>10s} {'goal':>10s}")
    for key in ("registration_error_mm", "registration_lateral_error_mm",
                "registration_axial_error_mm", "length_error_mm", "registration_error_deg",
                "marker_offset_xy_error_mm",
                "marker_axial_error_mm", "tip_error_xy_mm_at_bend", "tip_error_mm_at_bend",
                "pretension_error_mm", "residual_rms_mm", "duration_s", "wall_s", "samples",
                "dataset_tip_error_mm", "raw_minus_smoothed_rms_mm", "pretrain_mape_pct",
                "final_test_mape_pct"):
        if res.get(key) is None:
            continue
        op, goal = GOALS.get(key, ("", None))
        g = f"{op} {goal:g}" if goal is not None else ""
        print(f"{key:28s} {float(res[key]):10.4f} {g:>10s}")
    for name, v in (res.get("phases_s") or {}).items():
        print(f"  robot time {name:16s} {v:10.1f} s")
    for name, v in (res.get("forward_models_euclid_mm") or {}).items():
        print(f"  forward model {name:13s} {v:10.3f} mm (test split)")
    write_json(args.json, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
