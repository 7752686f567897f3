"""Forward-model pairs from a run log: l = s + zero - p from the encoders, the filtered tip."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.fkm_data import fit_fkm_from_run_log, fkm_pairs_from_run_log
from controller.kinematics import cable_lengths_from_angles, forward_tip
from controller.models.fkm import mean_errors
from controller.records.run_log import RunLog, TickRecord

S, D = 200.0, 8.0
ZERO = np.array([0.3, -0.2, 0.1, 0.4])  # a calibration's straight pose on the drives' scale


def _write_log(path, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A run log of ``n`` ticks on a CC robot; returns the true (lengths, tips)."""
    rng = np.random.default_rng(seed)
    theta, phi = rng.uniform(0.0, 1.0, n), rng.uniform(-np.pi, np.pi, n)
    lengths = cable_lengths_from_angles(theta, phi, S, D)
    tips = forward_tip(theta, phi, S)
    rec = TickRecord()
    with RunLog(path, write_interval_s=0.05, fsync_interval_s=0.1) as log:
        for k in range(n):
            rec.set_scalars(k * 0.004, 1, 0, 0.0)
            rec.actual[:] = ZERO + S - lengths[k]  # p = zero + s - l, as the loop commands
            rec.commanded[:] = rec.actual
            rec.filtered[:] = tips[k]
            if k == 7:
                rec.filtered[0] = np.nan  # a tick without an estimate is left out
            log.put(rec)
    return lengths, tips


def test_pairs_recover_cable_lengths_and_tips(tmp_path):
    lengths, tips = _write_log(tmp_path / "run_log.csv", 40)
    L, T = fkm_pairs_from_run_log(tmp_path / "run_log.csv", S, ZERO, every=1)
    keep = np.arange(40) != 7
    np.testing.assert_allclose(L, lengths[keep], atol=1e-3)  # the log keeps 4 decimals
    np.testing.assert_allclose(T, tips[keep], atol=1e-3)
    L2, _ = fkm_pairs_from_run_log(tmp_path / "run_log.csv", S, ZERO, every=3, t_min_s=0.02)
    np.testing.assert_allclose(L2, lengths[keep & (np.arange(40) * 0.004 >= 0.02)][::3],
                               atol=1e-3)


@pytest.mark.learned
def test_fit_from_run_log_learns_the_map(tmp_path):
    _write_log(tmp_path / "run_log.csv", 600, seed=1)
    m = fit_fkm_from_run_log(tmp_path / "run_log.csv", S, ZERO, hidden=16, epochs=40, every=1)
    rng = np.random.default_rng(2)
    theta, phi = rng.uniform(0.1, 0.9, 100), rng.uniform(-np.pi, np.pi, 100)
    true = forward_tip(theta, phi, S)
    err = mean_errors(m.predict(cable_lengths_from_angles(theta, phi, S, D)), true)
    spread = mean_errors(np.broadcast_to(true.mean(axis=0), true.shape), true)
    assert err["euclid"] < 0.2 * spread["euclid"], (err, spread)  # it learned the map


def test_bad_input_is_refused(tmp_path):
    _write_log(tmp_path / "run_log.csv", 20)
    with pytest.raises(ValueError, match="need at least 50"):
        fit_fkm_from_run_log(tmp_path / "run_log.csv", S, ZERO)
    with pytest.raises(ValueError, match="zero_mm must be 4 finite"):
        fkm_pairs_from_run_log(tmp_path / "run_log.csv", S, np.zeros(3))
    with pytest.raises(ValueError, match="every = 0"):
        fkm_pairs_from_run_log(tmp_path / "run_log.csv", S, ZERO, every=0)


def test_cli_fits_from_a_dataset_and_saves_a_loadable_file(rig, tmp_path, capsys):
    from calibration.fkm_data import main
    from calibration.train import cc_pretraining_set
    from controller.models.fkm_file import load_fkm

    ds_path = cc_pretraining_set(rig, n=120).save(tmp_path / "dataset.npz")
    out = tmp_path / "fkm.safetensors"
    assert main(["--dataset", str(ds_path), "--out", str(out), "--epochs", "5",
                 "--hidden", "8"]) == 0
    assert "120 pairs" in capsys.readouterr().out
    assert load_fkm(out, S, D).hidden == 8
    with pytest.raises(SystemExit):
        main(["--run-log", str(tmp_path / "run_log.csv"), "--out", str(out)])
    assert "--run-log needs --calibration" in capsys.readouterr().err
