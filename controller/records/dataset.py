"""Training datasets for the inverse (and forward) models: measured (tip, cable lengths) pairs.

Recorded on the rig by ``calibration.collect`` and on the simulated plant by
``simulator.datasets``: pairs (measured tip in frame B, cable lengths from the encoders),
l_i = s - (p_i - zero_i), with ``zero`` the homing result.

On-disk format (``.npz``, written atomically; ``numpy.load(path)`` opens it, no pickle):

========== ======== ======= ==================================================================
key        shape    dtype   meaning
========== ======== ======= ==================================================================
tip_mm     (N, 3)   float64 measured tip x, y, z in mm, frame B (tracker, with noise)
lengths_mm (N, 4)   float64 cable lengths l_1..l_4 in mm from the encoders
module_mm  (N, 4)   float64 encoder module positions in mm (+ = pulled in)
desired_mm (N, 2)   float64 the commanded desired tip x, y in mm
group      (N,)     int64   trajectory index (for the six circles: 0..5 = 36..216 mm)
train      (N,)     bool    True: training split, False: test split
meta       ()       str     JSON: name, s_mm, D_mm, counts_per_mm, noise_mm, seed, groups, ...
========== ======== ======= ==================================================================

``Dataset.to_frame()`` gives the same as a pandas DataFrame when pandas is installed.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from controller.records.atomic_io import atomic_write_bytes
from controller.rig_config import RigConfig

__all__ = ["DATASET_VERSION", "Dataset", "DatasetError", "random_split"]

DATASET_VERSION = 1
_KEYS = ("tip_mm", "lengths_mm", "module_mm", "desired_mm", "group", "train")


class DatasetError(ValueError):
    """A dataset file or array is malformed or does not fit the rig."""



@dataclass
class Dataset:
    """Recorded pairs (see the module docstring for fields and units)."""

    tip_mm: np.ndarray
    lengths_mm: np.ndarray
    module_mm: np.ndarray
    desired_mm: np.ndarray
    group: np.ndarray
    train: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.tip_mm = np.asarray(self.tip_mm, dtype=float)
        self.lengths_mm = np.asarray(self.lengths_mm, dtype=float)
        self.module_mm = np.asarray(self.module_mm, dtype=float)
        self.desired_mm = np.asarray(self.desired_mm, dtype=float)
        self.group = np.asarray(self.group, dtype=np.int64)
        self.train = np.asarray(self.train, dtype=bool)
        n = self.tip_mm.shape[0]
        want = {"tip_mm": (n, 3), "lengths_mm": (n, 4), "module_mm": (n, 4),
                "desired_mm": (n, 2), "group": (n,), "train": (n,)}
        for key, shape in want.items():
            if getattr(self, key).shape != shape:
                raise DatasetError(f"dataset field {key} has shape {getattr(self, key).shape}, "
                                   f"expected {shape}")
        for key in ("tip_mm", "lengths_mm", "module_mm", "desired_mm"):
            if not np.all(np.isfinite(getattr(self, key))):
                raise DatasetError(f"dataset field {key} holds NaN or infinite values")
        if n and np.any(self.lengths_mm <= 0):
            raise DatasetError("dataset field lengths_mm must be positive (cable lengths, mm)")

    def __len__(self) -> int:
        return int(self.tip_mm.shape[0])

    def subset(self, mask: np.ndarray) -> Dataset:
        """The samples where ``mask`` (bool (N,) or indices) selects."""
        return Dataset(self.tip_mm[mask], self.lengths_mm[mask], self.module_mm[mask],
                       self.desired_mm[mask], self.group[mask], self.train[mask],
                       dict(self.meta))

    def split(self) -> tuple[Dataset, Dataset]:
        """(training, test) by the stored ``train`` flags."""
        return self.subset(self.train), self.subset(~self.train)

    def save(self, path: str | Path) -> Path:
        """Write the ``.npz`` atomically (temp file, fsync, rename); returns the path."""
        path = Path(path)
        buf = io.BytesIO()
        meta = json.dumps({**self.meta, "version": DATASET_VERSION})
        np.savez(buf, **{k: getattr(self, k) for k in _KEYS}, meta=np.array(meta))
        atomic_write_bytes(path, buf.getvalue())
        return path

    @classmethod
    def load(cls, path: str | Path) -> Dataset:
        """Read a dataset written by :meth:`save` (never unpickles)."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in (*_KEYS, "meta") if k not in z.files]
                if missing:
                    raise DatasetError(f"{path}: not a dataset file, lacks {', '.join(missing)}")
                arrays = {k: z[k] for k in _KEYS}
                meta = json.loads(str(z["meta"]))
        except (OSError, ValueError) as exc:
            if isinstance(exc, DatasetError):
                raise
            raise DatasetError(f"cannot read dataset {path}: {exc}") from None
        if meta.get("version") != DATASET_VERSION:
            raise DatasetError(f"{path}: dataset version {meta.get('version')} is not supported "
                               f"(this code reads version {DATASET_VERSION})")
        return cls(**arrays, meta=meta)

    def check_rig(self, rig: RigConfig) -> None:
        """Raise DatasetError when the dataset was recorded for another geometry."""
        for key, have in (("s_mm", rig.robot.length_mm), ("D_mm", rig.robot.tendon_radius_mm)):
            want = self.meta.get(key)
            if want is None or not math.isclose(float(want), have, rel_tol=1e-9):
                raise DatasetError(f"dataset recorded for {key} = {want}, the rig has {have:g}")

    def to_frame(self) -> Any:
        """A pandas DataFrame with one column per value (needs pandas)."""
        import pandas as pd  # optional

        cols: dict[str, np.ndarray] = {}
        for key, names in (("tip_mm", "xyz"), ("desired_mm", "xy")):
            for i, c in enumerate(names):
                cols[f"{key[:-3]}_{c}_mm"] = getattr(self, key)[:, i]
        for i in range(4):
            cols[f"length_{i + 1}_mm"] = self.lengths_mm[:, i]
            cols[f"module_{i + 1}_mm"] = self.module_mm[:, i]
        cols["group"] = self.group
        cols["train"] = self.train
        return pd.DataFrame(cols)


def random_split(n: int, train_fraction: float = 0.8, seed: int = 0) -> np.ndarray:
    """Bool mask (n,): a random ``round(train_fraction * n)`` samples are True (training)."""
    if not 0.0 < train_fraction < 1.0:
        raise DatasetError(f"train_fraction = {train_fraction}: must be in (0, 1)")
    rng = np.random.default_rng(seed)
    mask = np.zeros(n, dtype=bool)
    mask[rng.permutation(n)[: round(train_fraction * n)]] = True
    return mask
