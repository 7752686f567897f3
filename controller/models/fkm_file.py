"""A fitted :class:`~controller.models.fkm.MLPForward` on disk: a safetensors weights file.

The file is a ``tdcr-weights`` file (``controller.models.weights``: one float32 tensor ``flat``,
metadata with format, version, layout, geometry s and D, sha256 checksum; written atomically,
never a pickle) whose architecture is :data:`FKM_ARCHITECTURE`. ``flat`` holds, in the order of
the ``layout`` metadata, the three linear layers (weight, bias) and the two scalers (the input
scaler on delta = l - s, the output scaler on the tip, mm). The inverse-model loader refuses
it (unknown architecture), and :func:`load_fkm` refuses anything but it: another architecture,
a layout that is not a 4 -> h -> h -> 3 MLP, other geometry, or a file that fails the checks of
:func:`controller.models.weights.read_weights` (unreadable, corrupt, wrong checksum).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from controller.models.fkm import MLPForward, _Scaler
from controller.models.weights import GEOMETRY_RTOL, WeightsError, read_weights, save_weights

__all__ = ["FKM_ARCHITECTURE", "FkmFileError", "fkm_layout", "load_fkm", "save_fkm"]

FKM_ARCHITECTURE = "fkm-mlp-v1"


class FkmFileError(WeightsError):
    """A forward-model file is unreadable, corrupt, or does not fit the rig."""


def fkm_layout(hidden: int) -> list[tuple[str, tuple[int, ...]]]:
    """(name, shape) of every array in the file of an MLP with ``hidden`` units per layer."""
    h = int(hidden)
    return [("net.0.weight", (h, 4)), ("net.0.bias", (h,)),
            ("net.2.weight", (h, h)), ("net.2.bias", (h,)),
            ("net.4.weight", (3, h)), ("net.4.bias", (3,)),
            ("x_mean", (4,)), ("x_std", (4,)), ("y_mean", (3,)), ("y_std", (3,))]


class _FkmFlat:
    """What ``save_weights`` needs of a model: flat vector, architecture, layout, geometry."""

    architecture = FKM_ARCHITECTURE

    def __init__(self, model: MLPForward, D_mm: float) -> None:
        self.layout = fkm_layout(model.hidden)
        self.s_mm = model.s
        self.D_mm = float(D_mm)
        params = dict(model.net.named_parameters())
        parts = [params[name.removeprefix("net.")].detach().numpy().ravel()
                 for name, _ in self.layout[:6]]
        parts += [model.x_scale.mean, model.x_scale.std, model.y_scale.mean, model.y_scale.std]
        self._flat = np.concatenate([np.asarray(p, dtype=np.float32).ravel() for p in parts])

    def get_flat(self) -> np.ndarray:
        return self._flat


def save_fkm(path: str | Path, model: MLPForward, D_mm: float,
             extra: dict[str, Any] | None = None) -> Path:
    """Write a fitted MLP forward model for a rig with tendon radius ``D_mm`` (and the model's
    own backbone length s) to ``path`` atomically; returns the path."""
    if not getattr(model, "_fitted", False):
        raise FkmFileError("refusing to save an MLPForward that was never fitted")
    if not (math.isfinite(D_mm) and D_mm > 0):
        raise FkmFileError(f"D_mm = {D_mm!r}: must be a positive tendon radius in mm")
    meta = {"hidden": model.hidden, **(extra or {})}
    try:
        return save_weights(path, _FkmFlat(model, D_mm), extra=meta)  # type: ignore[arg-type]
    except WeightsError as exc:
        raise FkmFileError(str(exc)) from None


def load_fkm(path: str | Path, s_mm: float, D_mm: float) -> MLPForward:
    """Read a forward-model file for a rig with backbone length ``s_mm`` and tendon radius
    ``D_mm`` (mm); refuses (:class:`FkmFileError`) what the module docstring lists."""
    try:
        wf = read_weights(path)
    except WeightsError as exc:
        raise FkmFileError(str(exc)) from None
    if wf.architecture != FKM_ARCHITECTURE:
        raise FkmFileError(f"{wf.path}: architecture {wf.architecture!r} is not a forward model "
                           f"(expected {FKM_ARCHITECTURE!r}; an inverse model's weights?)")
    try:
        hidden = int(wf.meta.get("hidden", ""))
    except ValueError:
        raise FkmFileError(f"{wf.path}: metadata 'hidden' is missing or not a whole "
                           "number") from None
    layout = fkm_layout(hidden)
    if json.loads(wf.meta["layout"]) != [[n, list(sh)] for n, sh in layout]:
        raise FkmFileError(f"{wf.path}: layout {wf.meta['layout']} is not that of a 4 -> "
                           f"{hidden} -> {hidden} -> 3 MLP")
    n = sum(math.prod(sh) for _, sh in layout)
    if wf.flat.shape[0] != n:
        raise FkmFileError(f"{wf.path}: {wf.flat.shape[0]} values, the layout needs {n}")
    for key, have in (("s_mm", float(s_mm)), ("D_mm", float(D_mm))):
        want = float(wf.meta[key])
        if abs(want - have) > GEOMETRY_RTOL * max(abs(have), 1.0):
            raise FkmFileError(f"{wf.path}: fitted for {key} = {want:g} mm, the rig has "
                               f"{key} = {have:g} mm; refit or use the matching rig file")
    arrays: dict[str, np.ndarray] = {}
    offset = 0
    for name, shape in layout:
        size = math.prod(shape)
        arrays[name] = wf.flat[offset:offset + size].reshape(shape)
        offset += size
    if np.any(arrays["x_std"] <= 0) or np.any(arrays["y_std"] <= 0):
        raise FkmFileError(f"{wf.path}: a scaler spread is not positive")
    model = MLPForward(float(s_mm), hidden, epochs=0)
    with torch.no_grad():
        for name, p in model.net.named_parameters():
            p.copy_(torch.from_numpy(arrays["net." + name].copy()))
    model.x_scale = _Scaler.of(arrays["x_mean"], arrays["x_std"])
    model.y_scale = _Scaler.of(arrays["y_mean"], arrays["y_std"])
    model._fitted = True
    model.refresh()
    return model
