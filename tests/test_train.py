"""The offline trainer's command line: dataset in, checked weights file out."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from calibration.train import TrainConfig, main
from controller.models import CCMINN
from controller.models.weights import load_weights
from simulator.datasets import CCPlant, record_trajectories


@pytest.mark.learned
def test_cli_trains_and_writes_loadable_weights(tmp_path, rig, capsys):
    s, D = rig.robot.length_mm, rig.robot.tendon_radius_mm
    ang = np.linspace(0, 2 * np.pi, 80, endpoint=False)
    paths = [r * np.column_stack([np.cos(ang), np.sin(ang)]) for r in (30.0, 60.0)]
    data = tmp_path / "d.npz"
    record_trajectories(CCPlant(s, D), rig, paths, seed=0).save(data)
    out = tmp_path / "w.safetensors"
    assert main(["--dataset", str(data), "--model", "ccminn", "--epochs", "10", "--lr", "3e-3",
                 "--batch-size", "16", "--pretrain", "--out", str(out), "--no-progress"]) == 0
    assert "CC pretraining" in capsys.readouterr().out
    model = CCMINN(s, D, seed=99)
    wf = load_weights(out, model)
    assert wf.meta["epochs"] == "10"
    assert float(wf.meta["final_test_mape_pct"]) < 1.0
    with torch.no_grad():
        pred = model(torch.tensor([[30.0, 0.0]]))
    assert torch.all(torch.abs(pred - s) < 0.2 * s)


def test_schedule_is_warm_then_cosine():
    cfg = TrainConfig(epochs=100, lr=1e-3, final_lr_ratio=0.1, warm_fraction=0.2)
    assert cfg.lr_at(0) == cfg.lr_at(19) == 1e-3
    lrs = [cfg.lr_at(e) for e in range(20, 100)]
    assert all(a >= b for a, b in itertools.pairwise(lrs))
    assert abs(cfg.lr_at(99) - 1e-4) < 1e-12


@pytest.mark.learned
def test_fine_sampling_resolves_early_epochs_without_changing_training(rig):
    from calibration.train import cc_pretraining_set, train

    data = cc_pretraining_set(rig, n=100, seed=1)
    cfg = TrainConfig(epochs=3, batch_size=10, lr=3e-3, seed=0)
    s, D = rig.robot.length_mm, rig.robot.tendon_radius_mm
    plain = train(CCMINN(s, D, seed=0), data, data, cfg, progress=False)
    fine = train(CCMINN(s, D, seed=0), data, data, cfg, progress=False, fine_epochs=2,
                 evals_per_epoch=5)
    assert plain.test_loss == fine.test_loss  # evaluating does not disturb the run
    epochs = [e for e, _ in fine.fine]
    assert epochs[0] == 0.0 and epochs[-1] == 2.0 and len(epochs) == 1 + 2 * 5
    assert all(a < b for a, b in itertools.pairwise(epochs))
    assert dict(fine.fine)[1.0] == fine.test_loss[1]
