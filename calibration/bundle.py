"""The calibration bundle: one directory per calibration, written atomically, checked on load.

Layout under a bundle root (``tdcr calibrate --out ROOT``)::

    ROOT/bundles/<YYYYmmdd-HHMMSS>/   one finished calibration
        manifest.json                 format, geometry, sha256 and size of every other file
        rig.toml                      snapshot of the rig file used
        calibration.json              zeroing + registration (``CalibrationResult``)
        zeroing.json, registration.json, preflight.json, summary.json
        dataset.npz                   the collected six circles (``Dataset``), when collected
        weights.safetensors           the inverse model (CCMINN), when trained
        report.md, figures/*.png
    ROOT/current -> bundles/<name>    the bundle in use (a symlink switched by rename)

Writing: the files go into ``ROOT/bundles/.tmp-<name>-<pid>/``, each fsynced, then the manifest,
the directory is fsynced and renamed to its name, and ``current`` is replaced by a new symlink
with one rename. An interrupted calibration leaves no bundle (its temporary directory is
removed, or at worst left under a ``.tmp-`` name that nothing reads) and ``current`` still
points at the previous one.

Loading (:func:`load_bundle`): every file's sha256 must match the manifest, no file may be
missing or unlisted, and the geometry of the manifest, the rig snapshot, the calibration and
the weights must match the rig's; otherwise :class:`BundleError` names the file.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from calibration.result import (
    CalibrationError,
    CalibrationResult,
    geometry_mismatch,
    json_digest,
    rig_geometry,
)
from controller.records.atomic_io import atomic_write_json, fsync_dir
from controller.rig_config import RigConfig

__all__ = [
    "BUNDLE_FORMAT",
    "Bundle",
    "BundleError",
    "bundle_geometry",
    "load_bundle",
    "resolve_bundle",
    "write_bundle",
]

BUNDLE_FORMAT = "tdcr-bundle/1"
MANIFEST = "manifest.json"
CURRENT = "current"
BUNDLES = "bundles"
TMP_PREFIX = ".tmp-"


class BundleError(ValueError):
    """A bundle is missing, incomplete, tampered with or for another rig geometry."""


@dataclass(frozen=True)
class Bundle:
    """A verified bundle: its directory, calibration and (optional) weights and dataset."""

    path: Path
    calibration: CalibrationResult
    weights_path: Path | None
    dataset_path: Path | None
    manifest: dict[str, Any]


bundle_geometry = rig_geometry  # the robot geometry a bundle is bound to


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def _fsync_tree(root: Path) -> None:
    for p in sorted(root.rglob("*"), key=lambda q: len(q.parts), reverse=True):
        if p.is_file():
            fd = os.open(str(p), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        elif p.is_dir():
            fsync_dir(p)
    fsync_dir(root)


def _unique_name(bundles: Path, name: str | None) -> str:
    base = name or time.strftime("%Y%m%d-%H%M%S")
    cand, k = base, 1
    while (bundles / cand).exists():
        k += 1
        cand = f"{base}-{k}"
    return cand


def write_bundle(root: str | Path, rig: RigConfig, build: Callable[[Path], None],
                 name: str | None = None, info: dict[str, Any] | None = None) -> Path:
    """Build a bundle under ``root`` atomically and make it ``current``; returns its path.

    ``build(tmp_dir)`` writes the bundle's files into ``tmp_dir``; if it raises (or the
    process is interrupted) no bundle appears and ``current`` is unchanged.
    """
    root = Path(root)
    bundles = root / BUNDLES
    bundles.mkdir(parents=True, exist_ok=True)
    name = _unique_name(bundles, name)
    tmp = bundles / f"{TMP_PREFIX}{name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        build(tmp)
        if (tmp / MANIFEST).exists():
            raise BundleError(f"build wrote {MANIFEST} itself; it is the bundle's own file")
        files = {rel: {"sha256": _sha256(tmp / rel), "bytes": (tmp / rel).stat().st_size}
                 for rel in _files(tmp)}
        body = {"format": BUNDLE_FORMAT, "name": name,
                "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "rig": rig.name, "geometry": bundle_geometry(rig), "files": files,
                "info": info or {}}
        atomic_write_json(tmp / MANIFEST, {**body, "manifest_sha256": json_digest(body)})
        _fsync_tree(tmp)
        final = bundles / name
        os.rename(tmp, final)
        fsync_dir(bundles)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    link_tmp = root / f"{TMP_PREFIX}{CURRENT}-{os.getpid()}"
    link_tmp.unlink(missing_ok=True)
    os.symlink(Path(BUNDLES) / name, link_tmp)
    os.replace(link_tmp, root / CURRENT)
    fsync_dir(root)
    return final


def resolve_bundle(path: str | Path) -> Path:
    """The bundle directory ``path`` names: a bundle itself, or a root with ``current``."""
    p = Path(path)
    if (p / MANIFEST).is_file():
        return p.resolve()
    if (p / CURRENT).exists():
        return (p / CURRENT).resolve()
    if not p.exists():
        raise BundleError(f"bundle {p} does not exist")
    raise BundleError(f"{p} is not a calibration bundle: no {MANIFEST} and no '{CURRENT}' "
                      "link (run tdcr calibrate --out with this folder)")


def _read_manifest(bdir: Path) -> dict[str, Any]:
    mpath = bdir / MANIFEST
    try:
        data = json.loads(mpath.read_text())
    except FileNotFoundError:
        raise BundleError(f"{mpath} is missing: not a complete bundle") from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BundleError(f"{mpath} is unreadable: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != BUNDLE_FORMAT:
        raise BundleError(f"{mpath}: not a {BUNDLE_FORMAT} manifest")
    want = data.pop("manifest_sha256", None)
    if want != json_digest(data):
        raise BundleError(f"{mpath}: the manifest fails its own checksum (changed or damaged)")
    return data


def _check_geometry(where: Path, geometry: dict[str, Any], rig: RigConfig) -> None:
    mismatch = geometry_mismatch(geometry, rig)
    if mismatch:
        raise BundleError(f"{where}: bundle {mismatch}; calibrate this rig (tdcr calibrate)")


def load_bundle(path: str | Path, rig: RigConfig) -> Bundle:
    """Verify and open the bundle at ``path`` (a bundle, or a root whose ``current`` is used)
    for ``rig``. Raises BundleError naming the offending file."""
    from controller.models.weights import WeightsError, model_from_file
    from controller.rig_config import RigConfigError, load_rig

    bdir = resolve_bundle(path)
    manifest = _read_manifest(bdir)
    files = manifest.get("files")
    if not isinstance(files, dict) or "calibration.json" not in files:
        raise BundleError(f"{bdir / MANIFEST}: lists no calibration.json")
    for rel, entry in sorted(files.items()):
        fp = bdir / rel
        if not fp.is_file():
            raise BundleError(f"{fp}: listed in the manifest but missing: incomplete bundle")
        if _sha256(fp) != entry.get("sha256"):
            raise BundleError(f"{fp}: fails its sha256 checksum: the file was changed or is "
                              "damaged; calibrate again or use another bundle")
    extra = sorted(set(_files(bdir)) - set(files) - {MANIFEST})
    if extra:
        raise BundleError(f"{bdir / extra[0]}: not listed in the manifest (added afterwards)")
    _check_geometry(bdir / MANIFEST, manifest.get("geometry", {}), rig)
    if "rig.toml" in files:
        try:
            snap = load_rig(bdir / "rig.toml")
        except RigConfigError as exc:
            raise BundleError(f"{bdir / 'rig.toml'}: the rig snapshot is invalid: {exc}"
                              ) from None
        _check_geometry(bdir / "rig.toml", bundle_geometry(snap), rig)
    try:
        calib = CalibrationResult.load(bdir / "calibration.json", rig)
    except CalibrationError as exc:
        raise BundleError(str(exc)) from None
    weights = bdir / "weights.safetensors" if "weights.safetensors" in files else None
    if weights is not None:
        try:
            model_from_file(weights, rig.robot.length_mm, rig.robot.tendon_radius_mm)
        except WeightsError as exc:
            raise BundleError(str(exc)) from None
    dataset = bdir / "dataset.npz" if "dataset.npz" in files else None
    return Bundle(bdir, calib, weights, dataset, manifest)
