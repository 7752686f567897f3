"""Shared pytest fixtures."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@pytest.fixture(scope="session")
def rig():
    """The shipped example rig."""
    from controller.rig_config import load_rig

    return load_rig()


@pytest.fixture(scope="session")
def sim_bundle(tmp_path_factory) -> dict:
    """A lab folder after docs/deploy.md's ``tdcr calibrate --rig "$RIG"`` on the emulated rig:
    ``{"cwd", "rig_path", "root"}``; ``root`` is ``cwd/calibrations`` (bundles/ and current).
    Zeroing, registration and the CC-pretrained weights; the data collection is skipped."""
    import shutil

    from _sim import calibrate_on_sim

    from controller.rig_config import default_rig_path

    cwd = tmp_path_factory.mktemp("lab")
    rig_path = cwd / "my_rig.toml"
    shutil.copyfile(default_rig_path(), rig_path)
    proc = calibrate_on_sim(cwd, rig_path, "--skip-collection", "--train", "pretrain")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return {"cwd": cwd, "rig_path": rig_path, "root": cwd / "calibrations"}
