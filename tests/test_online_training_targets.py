"""Released-tendon targets of the online update
(controller.learning.online_training.antagonist_targets) and the replica of online learning on the
plant that measures what they do."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from benchmarks.online_replica import loops_to, run_replica
from calibration.train import TrainConfig, pretrain_cc
from controller.kinematics import cable_lengths_from_tip
from controller.learning.online_training import Trainer, TrainerSpec, antagonist_targets, mape
from controller.model_names import DEFAULT_INVERSE_MODEL
from controller.models import make_inverse_model
from controller.rig_config import RigConfigError, load_rig

pytestmark = pytest.mark.learned  # rerun on another CPU's code paths: tests/test_cpu_paths.py

S = 200.0


def test_released_tendon_becomes_the_mirror_of_its_pulled_partner() -> None:
    lengths = np.array([
        [197.0, 201.0, 212.0, 199.5],   # 1 pulled, 3 released (slack, long); 4 pulled, 2 released
        [203.0, 200.0, 196.5, 200.0],   # 3 pulled, 1 released; pair 2/4 equal: left alone
    ])
    before = lengths.copy()
    out = antagonist_targets(lengths, S)
    np.testing.assert_array_equal(lengths, before)  # the input is not modified
    expected = np.array([
        [197.0, 2 * S - 199.5, 2 * S - 197.0, 199.5],
        [2 * S - 196.5, 200.0, 196.5, 200.0],
    ])
    np.testing.assert_allclose(out, expected)
    # module positions p = s - l of each pair are now opposite
    p = S - out
    np.testing.assert_allclose(p[:, 0], -p[:, 2])
    np.testing.assert_allclose(p[:, 1], -p[:, 3])


def test_bad_pool_shape_is_refused() -> None:
    with pytest.raises(ValueError, match=r"\(n, 4\)"):
        antagonist_targets(np.zeros((5, 3)), S)


def test_released_target_is_checked_and_read_from_the_rig(rig) -> None:
    assert TrainerSpec.from_rig(rig).released_target == rig.learning.released_target
    spec = TrainerSpec.from_rig(rig, released_target="encoder")
    assert spec.released_target == "encoder"
    with pytest.raises(ValueError, match="released_target"):
        TrainerSpec.from_rig(rig, released_target="mirror")
    with pytest.raises(RigConfigError, match="released_target"):
        load_rig(overrides={"learning": {"released_target": "mirror"}})


def _slack_pool(rig, n: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """CC pairs whose released tendons read a random extra release, as slack tendons do."""
    rng = np.random.default_rng(3)
    phi = rng.uniform(-np.pi, np.pi, n)
    r = rng.uniform(20.0, 90.0, n)
    tips = np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)
    lengths = cable_lengths_from_tip(tips[:, 0], tips[:, 1], S, rig.robot.tendon_radius_mm)
    lengths = np.asarray(lengths, dtype=float).reshape(n, 4)
    for i, j in ((0, 2), (1, 3)):
        rel_i = lengths[:, i] > lengths[:, j]
        extra = rng.uniform(0.0, 6.0, n)
        lengths[:, i] += np.where(rel_i, extra, 0.0)
        lengths[:, j] += np.where(~rel_i, extra, 0.0)
    return tips, lengths


@pytest.mark.parametrize("target", ["antagonist", "encoder"])
def test_update_trains_towards_the_chosen_targets(rig, target) -> None:
    model = make_inverse_model(DEFAULT_INVERSE_MODEL, S, rig.robot.tendon_radius_mm, seed=0)
    pretrain_cc(model, rig, TrainConfig(seed=0, batch_size=1, lr=1e-3))
    tips, lengths = _slack_pool(rig)
    trainer = Trainer(TrainerSpec.from_rig(rig, released_target=target),
                      model.get_flat().astype(np.float32))
    want = antagonist_targets(lengths, S) if target == "antagonist" else lengths
    np.testing.assert_allclose(trainer.targets(lengths), want)
    x = torch.tensor(tips, dtype=torch.float32)
    y = torch.tensor(want, dtype=torch.float32)
    res = trainer.update(tips, lengths)
    # the reported losses are on the chosen targets, and the update lowered that loss
    with torch.no_grad():
        assert res.loss_before == pytest.approx(float(mape(model(x), y)), rel=1e-5)
        assert res.accepted
        assert float(mape(trainer.model(x), y)) < res.loss_before


def test_antagonist_targets_make_online_learning_reach_one_percent() -> None:
    """Replica of tdcr run's learning on the plant (circle, rig defaults): with the released
    tendons trained towards their partners' mirror the RMVDPE falls below 1 % within six loops;
    with their encoder readings it does not (it stays above 7 %). Measured on the CPU paths of
    tests/test_cpu_paths.py: below 1 % from loop 4 or 5, loops 5-6 at 0.18-0.43 %; the
    encoder targets' loops at 7-20 %."""
    rig = load_rig()
    mirror = run_replica(rig, "circle", loops=6, released_target="antagonist")
    encoder = run_replica(rig, "circle", loops=6, released_target="encoder")
    assert mirror.rmvdpe_pct[0] == pytest.approx(encoder.rmvdpe_pct[0])  # same start
    assert mirror.rmvdpe_pct[0] > 5.0  # the pretrained model is far off, as in the paper
    at = loops_to(mirror.rmvdpe_pct)
    assert at is not None and at <= 6
    assert max(mirror.rmvdpe_pct[at - 1:]) < 1.0  # and it stays there
    assert loops_to(encoder.rmvdpe_pct) is None
