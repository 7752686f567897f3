"""Datasets recorded on the simulated plant, as the lab records them on the rig (the format:
``controller.records.dataset``).

A desired tip (x, y) on a trajectory is turned into module positions with the
constant-curvature inverse (eq. (7), exact z), the drives move there (command and encoder
quantised to whole counts, ``DrivesConfig.counts_per_mm``, as ``simulator.actuation`` reads its
encoders), the plant settles, and the tracker reports the tip (:class:`TrackerReadout`:
``simulator.tracker_model`` with the ``[plant.tracker]`` errors, its white noise scaled to
``noise_mm`` across the viewing axis, 0: an ideal tracker; mapped to frame B with the
registration and marker offset taken as calibrated). The recorded pair is (measured tip, cable
lengths from the encoders), l_i = s - (p_i - zero_i), with ``zero`` the homing result (the
plant's pretensioned straight pose unless given).

    python -m simulator.datasets --out six_circles.npz [--rig RIG] [--seed N]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from scipy.spatial.transform import Rotation

from controller.kinematics import cable_lengths_from_tip, tip_from_cable_lengths
from controller.records.dataset import Dataset, DatasetError, random_split
from controller.rig_config import RigConfig, load_rig
from controller.trajectories import (
    SIX_CIRCLE_SAMPLES,
    circle,
    data_collection_circles,
    six_circle_counts,
)

__all__ = ["CCPlant", "PlantLike", "TrackerReadout", "make_plant", "record_trajectories",
           "six_circles"]


class PlantStateLike(Protocol):
    """What a plant solve returns (simulator.plant.PlantState has more)."""

    tip_mm: np.ndarray


class PlantLike(Protocol):
    """The part of ``simulator.plant.Plant`` the recorder uses."""

    zero_mm: np.ndarray

    def solve(self, module_pos_mm: np.ndarray) -> PlantStateLike:
        """Settle at module positions (4,) mm; the state's ``tip_mm`` is (3,) in frame B.

        A plant with friction memory also has ``move_to`` (same signature), which the
        recorder prefers, and ``reset()``.
        """
        ...


@dataclass
class _CCState:
    tip_mm: np.ndarray


class CCPlant:
    """A constant-curvature stand-in plant (eqs. (1)-(7)): exact CC, no gravity, no friction."""

    def __init__(self, s_mm: float, D_mm: float, zero_mm: Sequence[float] = (0.0,) * 4) -> None:
        self.s = float(s_mm)
        self.D = float(D_mm)
        self.zero_mm = np.asarray(zero_mm, dtype=float).copy()

    def solve(self, module_pos_mm: np.ndarray) -> _CCState:
        """Tip (3,) mm of the CC arc whose cable lengths are s - (p - zero)."""
        lengths = self.s - (np.asarray(module_pos_mm, float) - self.zero_mm)
        return _CCState(tip_from_cable_lengths(lengths, self.s, self.D))


def make_plant(rig: RigConfig) -> PlantLike:
    """The simulator's plant when ``simulator.plant`` imports, else the CC stand-in."""
    try:
        from simulator.plant import Plant
    except ModuleNotFoundError as exc:  # only a missing simulator; its own errors propagate
        if exc.name not in ("simulator", "simulator.plant"):
            raise
        return CCPlant(rig.robot.length_mm, rig.robot.tendon_radius_mm)
    return Plant(rig)


class TrackerReadout:
    """The tip in frame B as the lab gets it from the tracker, one frame per sample.

    With ``simulator.tracker_model`` (and a plant state carrying ``tip_R``): the tracker model's
    frame (marker in frame T; noise on position and rotation, drifting bias, outliers, dropouts
    as ``[plant.tracker]`` sets them, the white noise scaled to ``noise_mm`` across the viewing
    axis when it differs from ``plant.tracker.noise_mm``, none of them at all when it is 0),
    mapped back to the tip in B with the registration and marker offset taken as exactly
    calibrated (the hidden truth). Otherwise tip + Gaussian noise ``noise_mm`` per axis.
    ``read`` returns None for a frame reported missing.
    """

    def __init__(self, rig: RigConfig, noise_mm: float, seed: int) -> None:
        self.noise = float(noise_mm)
        self.rng = np.random.default_rng(seed)
        self.rate = rig.tracker.frame_rate_hz
        self.k = 0
        self.model: Any = None
        try:
            from simulator.tracker_model import TrackerModel, with_noise
        except ModuleNotFoundError as exc:
            if exc.name not in ("simulator", "simulator.tracker_model"):
                raise
            return
        params = rig.plant.tracker
        if self.noise == 0.0 or self.noise != params.noise_mm:  # 0: an ideal tracker
            params = with_noise(params, self.noise)
        params = dataclasses.replace(params, seed=seed)
        self.model = TrackerModel(params, self.rate)
        self.R_TB, self.t_TB = self.model.T_tracker_base()
        self.offset = np.asarray(params.marker_offset_mm, float)

    @property
    def kind(self) -> str:
        """Which measurement model is in use (stored in the dataset's meta)."""
        return "simulator.tracker_model" if self.model is not None else "gaussian"

    def read(self, state: Any) -> np.ndarray | None:
        """Measured tip (3,) mm in frame B for a plant state, or None when missing."""
        tip = np.asarray(state.tip_mm, dtype=float)
        tip_R = getattr(state, "tip_R", None)
        if self.model is None or tip_R is None:
            return tip + self.rng.normal(0.0, self.noise, 3)
        t = self.k / self.rate
        self.k += 1
        self.model.update(t, tip, np.asarray(tip_R, dtype=float))
        frame = self.model.latest(math.inf)  # the frame just sampled, whatever its latency
        if frame is None or not frame.visible:
            return None
        R_marker = self.R_TB.T @ Rotation.from_quat(frame.quaternion,
                                                    scalar_first=True).as_matrix()
        marker = self.R_TB.T @ (frame.position_mm - self.t_TB)
        return marker - R_marker @ self.offset


def _quantise(p_mm: np.ndarray, counts_per_mm: float) -> np.ndarray:
    return np.round(p_mm * counts_per_mm) / counts_per_mm


def record_trajectories(plant: PlantLike, rig: RigConfig, paths: Sequence[np.ndarray], *,
                        seed: int = 0, noise_mm: float | None = None,
                        zero_mm: np.ndarray | None = None, train_fraction: float = 0.8,
                        name: str = "recorded") -> Dataset:
    """Drive the plant along each path ((n_k, 2) desired tips, mm) and record the pairs.

    Paths are visited in order from the straight pose (friction state carries over, as on the
    rig); the drives move to a path's first point unrecorded, then sample by sample.
    ``noise_mm`` defaults to ``rig.plant.tracker.noise_mm``; ``zero_mm`` (the homing result) to
    ``plant.zero_mm``. A path beyond ``safety.workspace_radius_mm``, or needing module positions
    outside the drives' software limits, is refused (DatasetError). A sample whose tracker frame
    reports the tool missing is dropped (``meta["groups"]`` counts the commanded points).
    """
    s = rig.robot.length_mm
    D = rig.robot.tendon_radius_mm
    cpm = rig.drives.counts_per_mm
    noise = rig.plant.tracker.noise_mm if noise_mm is None else float(noise_mm)
    zero = np.asarray(plant.zero_mm if zero_mm is None else zero_mm, dtype=float)
    tracker = TrackerReadout(rig, noise, seed)
    lo, hi = rig.drives.position_min_mm, rig.drives.position_max_mm
    tips, lengths, modules, desired, groups = [], [], [], [], []
    # the simulator's plant has friction memory: move_to subdivides a move into small solves
    move = getattr(plant, "move_to", plant.solve)
    if hasattr(plant, "reset"):
        plant.reset()
    for g, path in enumerate(paths):
        path = np.asarray(path, dtype=float)
        if path.ndim != 2 or path.shape[1] != 2 or len(path) == 0:
            raise DatasetError(f"path {g} has shape {path.shape}, expected (n, 2) x, y in mm")
        r_max = float(np.max(np.hypot(path[:, 0], path[:, 1])))
        if r_max > rig.safety.workspace_radius_mm:
            raise DatasetError(f"path {g} reaches {r_max:.1f} mm from the axis, beyond the "
                               f"workspace (safety.workspace_radius_mm = "
                               f"{rig.safety.workspace_radius_mm:g})")
        cmd = zero + (s - cable_lengths_from_tip(path[:, 0], path[:, 1], s, D, exact=True))
        if not np.all(np.isfinite(cmd)) or np.any(cmd < lo) or np.any(cmd > hi):
            raise DatasetError(f"path {g} needs module positions outside the drive limits "
                               f"[{lo:g}, {hi:g}] mm: it leaves the workspace")
        move(_quantise(cmd[0], cpm))
        for k in range(len(path)):
            p = _quantise(cmd[k], cpm)  # CSP target in counts; the encoder reads it back
            measured = tracker.read(move(p))
            if measured is None:  # the tracker reported the tool missing: no sample
                continue
            tips.append(measured)
            modules.append(p)
            lengths.append(s - (p - zero))
            desired.append(path[k])
            groups.append(g)
    n = len(tips)
    meta = {"name": name, "s_mm": s, "D_mm": D, "counts_per_mm": cpm, "noise_mm": noise,
            "seed": seed, "plant": type(plant).__module__ + "." + type(plant).__name__,
            "tracker": tracker.kind,
            "train_fraction": train_fraction, "groups": [len(p) for p in paths]}
    return Dataset(np.array(tips).reshape(n, 3), np.array(lengths).reshape(n, 4),
                   np.array(modules).reshape(n, 4), np.array(desired).reshape(n, 2),
                   np.array(groups, dtype=np.int64),
                   random_split(n, train_fraction, seed + 1), meta)


def six_circles(plant: PlantLike, rig: RigConfig, total: int = SIX_CIRCLE_SAMPLES,
                seed: int = 0, **kw: Any) -> Dataset:
    """The paper's six circles (36 ... 216 mm diameter), ``total`` samples, random 80/20 split.

    Each circle is one loop of ``controller.trajectories.circle`` with as many points as its
    share of ``total`` (see :func:`six_circle_counts`).
    """
    diameters = [2.0 * t.max_radius_mm() for t in data_collection_circles()]
    counts = six_circle_counts(total, diameters)
    paths = [circle(d, n).points for d, n in zip(diameters, counts, strict=True)]
    return record_trajectories(plant, rig, paths, seed=seed, name="six-circles", **kw)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: record the six-circle dataset on the simulated plant."""
    ap = argparse.ArgumentParser(prog="python -m simulator.datasets", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, type=Path, help="dataset .npz to write")
    ap.add_argument("--rig", type=Path, default=None, help="rig file (default: shipped rig)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rig = load_rig(args.rig)
    ds = six_circles(make_plant(rig), rig, seed=args.seed)
    ds.save(args.out)
    print(f"recorded {len(ds.tip_mm)} samples on the simulated plant; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
