"""Forward-model files: safetensors round trip, and every refusal names its problem."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from controller.kinematics import cable_lengths_from_angles
from controller.models import make_inverse_model
from controller.models.fkm import MLPForward
from controller.models.fkm_file import FKM_ARCHITECTURE, FkmFileError, load_fkm, save_fkm
from controller.models.weights import WeightsError, model_from_file, read_weights, save_weights
from tests._fkm import cc_fitted_mlp

S, D = 200.0, 8.0


@pytest.fixture(scope="module")
def fkm() -> MLPForward:
    return cc_fitted_mlp(200, hidden=10, epochs=5, seed=2, data_seed=5)


def _probe() -> np.ndarray:
    rng = np.random.default_rng(9)
    theta, phi = rng.uniform(0.0, 1.0, 20), rng.uniform(-np.pi, np.pi, 20)
    return cable_lengths_from_angles(theta, phi, S, D)


def test_round_trip_gives_the_same_model(fkm, tmp_path):
    path = save_fkm(tmp_path / "fkm.safetensors", fkm, D, extra={"dataset": "cc"})
    wf = read_weights(path)
    assert wf.architecture == FKM_ARCHITECTURE and wf.meta["dataset"] == "cc"
    assert wf.meta["hidden"] == "10" and wf.s_mm == S and wf.D_mm == D
    assert wf.meta["checksum"].startswith("sha256:")
    back = load_fkm(path, S, D)
    L = _probe()
    np.testing.assert_allclose(back.predict(L), fkm.predict(L), atol=1e-4)
    np.testing.assert_allclose(back.jacobian(L[3]), fkm.jacobian(L[3]), rtol=1e-5, atol=1e-6)
    assert back.hidden == 10


def test_refuses_other_geometry(fkm, tmp_path):
    path = save_fkm(tmp_path / "fkm.safetensors", fkm, D)
    with pytest.raises(FkmFileError, match=r"fitted for s_mm = 200 mm, the rig has s_mm = 180"):
        load_fkm(path, 180.0, D)
    with pytest.raises(FkmFileError, match=r"D_mm = 8 mm, the rig has D_mm = 9"):
        load_fkm(path, S, 9.0)


def test_refuses_corrupt_and_truncated_files(fkm, tmp_path):
    path = save_fkm(tmp_path / "fkm.safetensors", fkm, D)
    raw = bytearray(path.read_bytes())
    raw[-5] ^= 0xFF  # a flipped bit in the weights
    bad = tmp_path / "flipped.safetensors"
    bad.write_bytes(bytes(raw))
    with pytest.raises(FkmFileError, match="checksum mismatch"):
        load_fkm(bad, S, D)
    short = tmp_path / "short.safetensors"
    short.write_bytes(path.read_bytes()[:-40])
    with pytest.raises(FkmFileError, match="not a readable safetensors"):
        load_fkm(short, S, D)
    with pytest.raises(FkmFileError, match="cannot read"):
        load_fkm(tmp_path / "missing.safetensors", S, D)


def test_never_unpickles(fkm, tmp_path):
    """A pickle (which could run code when loaded) is refused as not safetensors."""
    path = tmp_path / "fkm.pkl"
    path.write_bytes(pickle.dumps({"net": fkm.net.state_dict()}))
    with pytest.raises(FkmFileError, match="not a readable safetensors"):
        load_fkm(path, S, D)


def test_inverse_and_forward_files_are_not_mixed_up(fkm, tmp_path):
    inv = make_inverse_model("ccminn", S, D)
    inv_path = save_weights(tmp_path / "ccminn.safetensors", inv)
    with pytest.raises(FkmFileError, match="not a forward model"):
        load_fkm(inv_path, S, D)
    fkm_path = save_fkm(tmp_path / "fkm.safetensors", fkm, D)
    with pytest.raises(WeightsError, match="unknown architecture 'fkm-mlp-v1'"):
        model_from_file(fkm_path, S, D)


def test_refuses_to_save_an_unfitted_model_or_a_bad_radius(fkm, tmp_path):
    with pytest.raises(FkmFileError, match="never fitted"):
        save_fkm(tmp_path / "a.safetensors", MLPForward(S, hidden=4), D)
    with pytest.raises(FkmFileError, match="tendon radius"):
        save_fkm(tmp_path / "b.safetensors", fkm, -1.0)
    assert not (tmp_path / "a.safetensors").exists()
