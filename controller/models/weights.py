"""Model weights on disk: one safetensors file, never a pickle.

The file holds one tensor, ``flat`` (float32, 1-D: the model's flat weight vector, see
``controller.models.flat``) and string metadata:

* ``format``: ``tdcr-weights``, ``version``: :data:`FORMAT_VERSION`
* ``architecture``: e.g. ``ccminn-v1``; ``layout``: JSON list of [name, shape]
* ``s_mm``, ``D_mm``: the rig geometry the model was built and trained for
* ``checksum``: ``sha256:`` + hex digest of the float32 bytes of ``flat`` (little-endian)
* anything the caller adds (``extra``), e.g. the dataset or the training epochs

Loading refuses, with a :class:`WeightsError` naming the problem, a file that is not a readable
safetensors file, lacks a field, fails its checksum, or does not match the model's architecture,
layout or geometry. Writing is atomic: a temporary file in the same folder, fsync, rename.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from controller.models.flat import FlatModule, copy_flat
from controller.records.atomic_io import atomic_write_bytes

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "WeightsError",
    "WeightsFile",
    "checksum",
    "load_weights",
    "model_from_file",
    "read_weights",
    "save_weights",
]

FORMAT_NAME = "tdcr-weights"
FORMAT_VERSION = 1
GEOMETRY_RTOL = 1e-6  # s and D must match the rig to this relative tolerance
_REQUIRED = ("format", "version", "architecture", "layout", "s_mm", "D_mm", "checksum")


class WeightsError(ValueError):
    """A weights file is unreadable, corrupt, or does not fit the model or the rig."""


class WeightsFile:
    """What :func:`read_weights` returns: the flat vector and the metadata of one file."""

    def __init__(self, path: Path, flat: np.ndarray, meta: dict[str, str]) -> None:
        self.path = path
        self.flat = flat
        self.meta = meta

    @property
    def architecture(self) -> str:
        """Architecture name, e.g. ``ccminn-v1``."""
        return self.meta["architecture"]

    @property
    def s_mm(self) -> float:
        """Backbone length the weights were trained for (mm)."""
        return float(self.meta["s_mm"])

    @property
    def D_mm(self) -> float:
        """Tendon radius the weights were trained for (mm)."""
        return float(self.meta["D_mm"])


def checksum(flat: np.ndarray) -> str:
    """``sha256:<hex>`` of the little-endian float32 bytes of a 1-D weight vector."""
    data = np.ascontiguousarray(flat, dtype="<f4").tobytes()
    return "sha256:" + hashlib.sha256(data).hexdigest()


def _layout_json(model: FlatModule) -> str:
    return json.dumps([[name, list(shape)] for name, shape in model.layout])


def save_weights(path: str | Path, model: FlatModule, extra: dict[str, Any] | None = None
                 ) -> Path:
    """Write ``model``'s flat weights and metadata to ``path`` atomically; returns the path.

    ``extra``: more metadata (values turned into strings); it cannot override the fixed fields.
    """
    path = Path(path)
    flat = model.get_flat()
    if not np.all(np.isfinite(flat)):
        raise WeightsError(f"refusing to save {path}: the weights hold NaN or infinite values")
    meta = {str(k): str(v) for k, v in (extra or {}).items()}
    clash = sorted(set(meta) & set(_REQUIRED))
    if clash:
        raise WeightsError(f"extra metadata may not set reserved field(s) {', '.join(clash)}")
    meta.update({
        "format": FORMAT_NAME,
        "version": str(FORMAT_VERSION),
        "architecture": model.architecture,
        "layout": _layout_json(model),
        "s_mm": repr(float(model.s_mm)),
        "D_mm": repr(float(model.D_mm)),
        "checksum": checksum(flat),
    })
    data = st_save({"flat": flat.astype("<f4")}, metadata=meta)
    atomic_write_bytes(path, data)
    return path


def read_weights(path: str | Path) -> WeightsFile:
    """Read and verify one weights file (format, version, fields, checksum).

    Does not check it against a model; :func:`load_weights` does.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise WeightsError(f"cannot read weights file {path}: {exc.strerror or exc}") from None
    try:
        tensors = st_load(raw)
        meta = _metadata(raw)
    except (SafetensorError, ValueError, json.JSONDecodeError) as exc:
        raise WeightsError(f"{path} is not a readable safetensors weights file (corrupt or "
                           f"truncated?): {exc}") from None
    missing = [k for k in _REQUIRED if k not in meta]
    if missing:
        raise WeightsError(f"{path}: metadata lacks {', '.join(missing)}; not a {FORMAT_NAME} "
                           "file")
    if meta["format"] != FORMAT_NAME:
        raise WeightsError(f"{path}: format is {meta['format']!r}, expected {FORMAT_NAME!r}")
    if meta["version"] != str(FORMAT_VERSION):
        raise WeightsError(f"{path}: format version {meta['version']} is not supported "
                           f"(this code reads version {FORMAT_VERSION})")
    if set(tensors) != {"flat"}:
        raise WeightsError(f"{path}: expected exactly one tensor 'flat', found "
                           f"{sorted(tensors)}")
    flat = tensors["flat"]
    if flat.dtype != np.float32 or flat.ndim != 1:
        raise WeightsError(f"{path}: tensor 'flat' is {flat.dtype} with shape {flat.shape}, "
                           "expected 1-D float32")
    got = checksum(flat)
    if got != meta["checksum"]:
        raise WeightsError(f"{path}: checksum mismatch (file says {meta['checksum']}, data "
                           f"gives {got}): the file is corrupt")
    return WeightsFile(path, flat, meta)


def _metadata(raw: bytes) -> dict[str, str]:
    """The ``__metadata__`` table of a safetensors byte string (after st_load parsed it)."""
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8:8 + n])
    meta = header.get("__metadata__") or {}
    if not isinstance(meta, dict):
        raise ValueError("__metadata__ is not a table")
    return {str(k): str(v) for k, v in meta.items()}


#: architecture -> model name (ccminn-v2: CCMINN with the pull input)
ARCHITECTURES = {"ccminn-v1": "ccminn", "ccminn-v2": "ccminn-pull", "fnn-v1": "fnn"}


def model_from_file(path: str | Path, s_mm: float, D_mm: float) -> tuple[FlatModule, WeightsFile]:
    """Build the inverse model a weights file names, for the rig's s and D (mm), and load it.

    Refuses (WeightsError) an unknown architecture and everything :func:`load_weights` refuses,
    a geometry other than the rig's included.
    """
    from controller.models import make_inverse_model

    wf = read_weights(path)
    name = ARCHITECTURES.get(wf.architecture)
    if name is None:
        raise WeightsError(f"{wf.path}: unknown architecture {wf.architecture!r}; known: "
                           f"{', '.join(ARCHITECTURES)}")
    model = make_inverse_model(name, s_mm, D_mm)
    return model, load_weights(path, model)


def load_weights(path: str | Path, model: FlatModule | torch.jit.ScriptModule,
                 architecture: str | None = None) -> WeightsFile:
    """Verify ``path`` against ``model`` and copy its weights into ``model.flat``.

    ``model`` is an eager :class:`FlatModule` or its scripted export (pass ``architecture``
    for a scripted one, whose class attributes are gone). Refuses (WeightsError) a mismatched
    architecture, layout, length or geometry s, D (the model is built from the rig, so this is the
    rig check); the model is left unchanged then. Returns the file's contents.
    """
    wf = read_weights(path)
    arch = architecture or getattr(model, "architecture", None)
    if arch is None:
        raise WeightsError("cannot tell the model's architecture; pass architecture=")
    if wf.architecture != arch:
        raise WeightsError(f"{wf.path}: weights are for architecture {wf.architecture!r}, the "
                           f"model is {arch!r}")
    if isinstance(model, FlatModule) and wf.meta["layout"] != _layout_json(model):
        raise WeightsError(f"{wf.path}: layer layout {wf.meta['layout']} does not match the "
                           f"model's {_layout_json(model)}")
    n = int(model.flat.numel())
    if wf.flat.shape[0] != n:
        raise WeightsError(f"{wf.path}: {wf.flat.shape[0]} weights, the model has {n}")
    for key, have in (("s_mm", float(model.s_mm)), ("D_mm", float(model.D_mm))):
        want = float(wf.meta[key])
        if abs(want - have) > GEOMETRY_RTOL * max(abs(have), 1.0):
            raise WeightsError(f"{wf.path}: trained for {key} = {want:g} mm, the rig has "
                               f"{key} = {have:g} mm; retrain or use the matching rig file")
    copy_flat(model, wf.flat)
    return wf
