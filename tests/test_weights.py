"""Weights files: round trip, metadata, refusal of mismatched or corrupt files, atomic write."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch
from safetensors.numpy import save_file

from controller.models import CCMINN, FNN, CCMINNPull, script_and_warm
from controller.models.weights import (
    FORMAT_VERSION,
    WeightsError,
    checksum,
    load_weights,
    model_from_file,
    read_weights,
    save_weights,
)

S, D = 200.0, 8.0


@pytest.fixture
def saved(tmp_path):
    m = CCMINN(S, D, seed=1)
    path = save_weights(tmp_path / "w.safetensors", m, extra={"epochs": 7})
    return m, path


def test_round_trip_and_metadata(saved):
    m, path = saved
    target = CCMINN(S, D, seed=2)
    assert not np.array_equal(target.get_flat(), m.get_flat())
    wf = load_weights(path, target)
    np.testing.assert_array_equal(target.get_flat(), m.get_flat())
    assert wf.architecture == "ccminn-v1"
    assert (wf.s_mm, wf.D_mm) == (S, D)
    assert wf.meta["version"] == str(FORMAT_VERSION)
    assert wf.meta["epochs"] == "7"
    assert wf.meta["checksum"] == checksum(m.get_flat())
    assert [n for n, _ in json.loads(wf.meta["layout"])] == [n for n, _ in m.layout]


def test_load_into_scripted_module(saved):
    m, path = saved
    live = CCMINN(S, D, seed=3)
    scripted = script_and_warm(live, torch.zeros(1, 2), warmup=2)
    load_weights(path, scripted, architecture="ccminn-v1")
    tips = torch.tensor([[20.0, -40.0], [0.0, 0.0]])
    with torch.no_grad():
        torch.testing.assert_close(scripted(tips), m(tips))


def test_refuses_other_architecture(saved):
    _, path = saved
    fnn = FNN(S, D)
    before = fnn.get_flat()
    with pytest.raises(WeightsError, match=r"architecture 'ccminn-v1'.*'fnn-v1'"):
        load_weights(path, fnn)
    np.testing.assert_array_equal(fnn.get_flat(), before)


def test_pull_input_weights_load_as_the_pull_model_only(tmp_path):
    """A file of CCMINN with the pull input (ccminn-v2) loads as that model, and is never read
    into the paper's input layer (nor the paper's into it)."""
    pull = CCMINNPull(S, D, seed=4)
    path = tmp_path / "pull.safetensors"
    save_weights(path, pull)
    model, wf = model_from_file(path, S, D)
    assert wf.architecture == "ccminn-v2" and isinstance(model, CCMINNPull)
    assert model.model_name == "ccminn-pull" and model.pull_input
    tips = torch.tensor([[20.0, -40.0], [-35.0, 10.0]])
    with torch.no_grad():
        torch.testing.assert_close(model(tips), pull(tips))
        # the same weights behind the paper's input give other cable lengths
        paper = CCMINN(S, D)
        paper.set_flat(pull.get_flat())
        assert not torch.allclose(paper(tips), pull(tips))
    with pytest.raises(WeightsError, match=r"architecture 'ccminn-v2', the model is 'ccminn-v1'"):
        load_weights(path, CCMINN(S, D))


def test_refuses_other_geometry(saved):
    _, path = saved
    with pytest.raises(WeightsError, match="s_mm = 200 mm, the rig has s_mm = 250"):
        load_weights(path, CCMINN(250.0, D))
    with pytest.raises(WeightsError, match="D_mm"):
        load_weights(path, CCMINN(S, 6.0))


def test_refuses_other_layout(saved):
    _, path = saved
    with pytest.raises(WeightsError, match="layout"):
        load_weights(path, CCMINN(S, D, hidden=16))


def test_refuses_flipped_byte(saved):
    _, path = saved
    raw = bytearray(path.read_bytes())
    raw[-5] ^= 0x40  # inside the tensor data
    path.write_bytes(bytes(raw))
    with pytest.raises(WeightsError, match="checksum mismatch"):
        load_weights(path, CCMINN(S, D))


def test_refuses_truncated_and_garbage_files(saved, tmp_path):
    _, path = saved
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(WeightsError, match="not a readable safetensors"):
        read_weights(path)
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\xff" * 64)
    with pytest.raises(WeightsError, match="not a readable safetensors"):
        read_weights(junk)
    with pytest.raises(WeightsError, match="cannot read"):
        read_weights(tmp_path / "missing.safetensors")


def test_refuses_pickle_and_foreign_safetensors(tmp_path):
    pk = tmp_path / "w.pt"
    pk.write_bytes(pickle.dumps({"flat": np.zeros(720, np.float32)}))
    with pytest.raises(WeightsError, match="not a readable safetensors"):
        read_weights(pk)
    foreign = tmp_path / "foreign.safetensors"
    save_file({"flat": np.zeros(720, np.float32)}, str(foreign))
    with pytest.raises(WeightsError, match="lacks"):
        read_weights(foreign)


def test_refuses_non_finite_weights(tmp_path):
    m = CCMINN(S, D)
    with torch.no_grad():
        m.flat[0] = float("nan")
    with pytest.raises(WeightsError, match="NaN"):
        save_weights(tmp_path / "w.safetensors", m)
    assert list(tmp_path.iterdir()) == []


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path):
    path = tmp_path / "sub" / "w.safetensors"
    save_weights(path, CCMINN(S, D, seed=1))
    m2 = CCMINN(S, D, seed=2)
    save_weights(path, m2)
    assert [p.name for p in path.parent.iterdir()] == ["w.safetensors"]
    np.testing.assert_array_equal(read_weights(path).flat, m2.get_flat())
    with pytest.raises(WeightsError, match="reserved"):
        save_weights(path, m2, extra={"checksum": "x"})


def test_model_from_file_builds_the_named_architecture(tmp_path, rig):
    s, D = rig.robot.length_mm, rig.robot.tendon_radius_mm
    fnn = FNN(s, D, seed=4)
    path = save_weights(tmp_path / "fnn.safetensors", fnn)
    model, wf = model_from_file(path, s, D)
    assert isinstance(model, FNN) and wf.architecture == "fnn-v1"
    np.testing.assert_array_equal(model.get_flat(), fnn.get_flat())
    with pytest.raises(WeightsError, match="s_mm"):
        model_from_file(path, s + 10.0, D)


def test_model_from_file_refuses_unknown_architecture(tmp_path):
    class Odd(CCMINN):
        architecture = "odd-v9"

    path = save_weights(tmp_path / "odd.safetensors", Odd(S, D))
    with pytest.raises(WeightsError, match="unknown architecture 'odd-v9'"):
        model_from_file(path, S, D)
