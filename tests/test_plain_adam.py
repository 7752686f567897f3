"""calibration.train.PlainAdam: the de novo pretraining's Adam gives torch.optim.Adam's
weights to the bit, and the pretraining it serves does not import torch._dynamo."""

from __future__ import annotations

import subprocess
import sys

import torch

from calibration import train
from controller.models import make_inverse_model
from controller.rig_config import load_rig


def _pretrained(rig, optimiser) -> torch.Tensor:
    torch.manual_seed(0)
    model = make_inverse_model("ccminn", rig.robot.length_mm, rig.robot.tendon_radius_mm, seed=0)
    x, y = train.to_tensors(train.cc_pretraining_set(rig, n=100, seed=0))
    train._epoch(model, optimiser(model), x, y, 1, torch.Generator().manual_seed(0))
    return model.flat.detach().clone()


def test_plain_adam_is_torch_adam_to_the_bit():
    rig = load_rig()
    ours = _pretrained(rig, lambda m: train.PlainAdam(m.parameters(), 1e-3))
    theirs = _pretrained(rig, lambda m: torch.optim.Adam(m.parameters(), lr=1e-3, foreach=False))
    start = make_inverse_model("ccminn", rig.robot.length_mm, rig.robot.tendon_radius_mm,
                               seed=0).flat.detach()
    assert not torch.equal(ours, start)  # it trained
    assert torch.equal(ours, theirs)


def test_the_de_novo_start_does_not_import_dynamo():
    code = ("import sys; from calibration.train import pretrain_de_novo; "
            "from controller.rig_config import load_rig; pretrain_de_novo(load_rig()); "
            "print('torch._dynamo' in sys.modules)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == "False"
