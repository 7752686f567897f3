"""Offline training of the inverse models (CCMINN, FNN) on a recorded dataset.

Loss: MAPE, eq. (10) of Duan et al. (2025): 100/n sum |l_pred - l_true| / l_true over all samples
and all four cable lengths (percent). The same optimiser, batch size and schedule serve every
model (:class:`TrainConfig`); seeds fix the initial weights and the batch order.

``pretrain_cc`` is the sec. 3.1.1 step: one epoch on the 100 constant-curvature pairs, so that a
fresh model's first outputs are not random.

CLI: ``python -m calibration.train --dataset six.npz --model ccminn --out w.safetensors``
(record one on the simulated plant first with ``python -m simulator.datasets --out six.npz``).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from controller.kinematics import cable_lengths_from_angles, forward_tip
from controller.model_names import DEFAULT_INVERSE_MODEL
from controller.models import INVERSE_MODELS, make_inverse_model
from controller.models.flat import FlatModule
from controller.models.weights import save_weights
from controller.records.dataset import Dataset, DatasetError
from controller.rig_config import RigConfig, load_rig

__all__ = ["PRETRAIN_RADIUS_MM", "History", "TrainConfig", "cc_pretraining_set", "evaluate", "mape",
           "pretrain_cc", "to_tensors", "train"]


@dataclass(frozen=True)
class TrainConfig:
    """Optimiser and schedule, shared by CCMINN and the FNN.

    Adam at ``lr`` for the first ``warm_fraction`` of the epochs, then a cosine decay to
    ``lr * final_lr_ratio`` at the last epoch (stepped per epoch).
    """

    epochs: int = 300
    batch_size: int = 32
    lr: float = 1e-3
    final_lr_ratio: float = 0.03
    warm_fraction: float = 0.1
    seed: int = 0

    def __post_init__(self) -> None:
        if self.epochs < 0 or self.batch_size < 1:
            raise ValueError(f"epochs must be >= 0 and batch_size >= 1, got {self.epochs}, "
                             f"{self.batch_size}")
        if not (self.lr > 0 and 0 < self.final_lr_ratio <= 1 and 0 <= self.warm_fraction <= 1):
            raise ValueError("lr must be > 0, final_lr_ratio in (0, 1], warm_fraction in [0, 1]")

    def lr_at(self, epoch: int) -> float:
        """Learning rate for epoch ``epoch`` (0-based)."""
        warm = int(self.warm_fraction * self.epochs)
        if epoch < warm or self.epochs <= warm + 1:
            return self.lr
        u = (epoch - warm) / (self.epochs - warm - 1)
        return self.lr * (self.final_lr_ratio + (1 - self.final_lr_ratio)
                          * 0.5 * (1 + math.cos(math.pi * min(u, 1.0))))


@dataclass
class History:
    """Per-epoch MAPE in percent; index 0 is before training, index e after epoch e."""

    train_loss: list[float] = field(default_factory=list)
    test_loss: list[float] = field(default_factory=list)
    config: dict[str, float] = field(default_factory=dict)
    #: finer test-loss samples: (epochs trained, may be fractional; test MAPE %), see train()
    fine: list[tuple[float, float]] = field(default_factory=list)


#: the pretraining disk's radius on the 200 mm robot: the largest data circle's (216 mm)
PRETRAIN_RADIUS_MM = 108.0


def cc_pretraining_set(rig: RigConfig, n: int = 100, seed: int = 0,
                       max_radius_mm: float | None = None) -> Dataset:
    """The sec. 3.1.1 pretraining set: ``n`` pairs from the constant-curvature model alone.

    Tips are uniform over the disk of radius ``max_radius_mm`` (None: the largest data circle's
    :data:`PRETRAIN_RADIUS_MM` scaled by s / 200 mm, the same bend on any length, so that a
    short robot stays below the 0.7 s limit): a bending direction phi uniform, a tip radius
    r = R sqrt(u), theta solving the CC arc r(theta) (bisection); tip and lengths by eqs. (1)
    and the arc, so the pairs are exact CC. All are training samples; module positions assume
    zero = 0.
    """
    s = rig.robot.length_mm
    D = rig.robot.tendon_radius_mm
    if max_radius_mm is None:
        max_radius_mm = PRETRAIN_RADIUS_MM * s / 200.0
    if not 0 < max_radius_mm < 0.7 * s:
        raise DatasetError(f"max_radius_mm = {max_radius_mm}: must be in (0, 0.7 s)")
    rng = np.random.default_rng(seed)
    phi = rng.uniform(-np.pi, np.pi, n)
    r = max_radius_mm * np.sqrt(rng.uniform(0.0, 1.0, n))
    lo = np.zeros(n)
    hi = np.full(n, 2.3)
    for _ in range(60):  # r(theta) = s (1 - cos theta)/theta increases on (0, 2.33)
        mid = 0.5 * (lo + hi)
        up = s * (1.0 - np.cos(mid)) / np.maximum(mid, 1e-300) < r
        lo = np.where(up, mid, lo)
        hi = np.where(up, hi, mid)
    theta = 0.5 * (lo + hi)
    tip = forward_tip(theta, phi, s)
    lengths = cable_lengths_from_angles(theta, phi, s, D)
    meta = {"name": "cc-pretraining", "s_mm": s, "D_mm": D, "seed": seed, "noise_mm": 0.0,
            "plant": "constant-curvature model", "max_radius_mm": max_radius_mm}
    return Dataset(tip, lengths, s - lengths, tip[:, :2].copy(), np.zeros(n, np.int64),
                   np.ones(n, bool), meta)


def mape(pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """Eq. (10): mean absolute percentage error in percent over all entries."""
    return 100.0 * torch.mean(torch.abs(pred - true) / torch.abs(true))


def to_tensors(ds: Dataset) -> tuple[torch.Tensor, torch.Tensor]:
    """(tips (N, 2) x, y mm, cable lengths (N, 4) mm) as float32 tensors."""
    return (torch.as_tensor(ds.tip_mm[:, :2], dtype=torch.float32),
            torch.as_tensor(ds.lengths_mm, dtype=torch.float32))


def evaluate(model: torch.nn.Module, ds: Dataset | tuple[torch.Tensor, torch.Tensor]) -> float:
    """MAPE (percent) of ``model`` on a dataset."""
    x, y = to_tensors(ds) if isinstance(ds, Dataset) else ds
    with torch.no_grad():
        return float(mape(model(x), y))


def _epoch(model: torch.nn.Module, opt: torch.optim.Optimizer | PlainAdam, x: torch.Tensor,
           y: torch.Tensor, batch_size: int, gen: torch.Generator, checkpoints: int = 1,
           at_checkpoint: Callable[[float], None] | None = None) -> None:
    """One pass over (x, y) in shuffled batches; ``at_checkpoint(fraction)`` is called after
    each of ``checkpoints`` equal parts of the epoch but the last (model in eval mode then)."""
    model.train()
    order = torch.randperm(x.shape[0], generator=gen)
    starts = list(range(0, x.shape[0], batch_size))
    marks = {round(len(starts) * c / checkpoints) for c in range(1, checkpoints)}
    for j, i in enumerate(starts):
        idx = order[i:i + batch_size]
        opt.zero_grad(set_to_none=False)
        loss = mape(model(x[idx]), y[idx])
        loss.backward()
        opt.step()
        if at_checkpoint is not None and j + 1 in marks:
            model.eval()
            at_checkpoint((j + 1) / len(starts))
            model.train()
    model.eval()


def _optimiser(model: torch.nn.Module, lr: float) -> torch.optim.Optimizer:
    # foreach=False: for ~700 parameters in ten tensors the plain loop is the faster one
    return torch.optim.Adam(model.parameters(), lr=lr, foreach=False)


class PlainAdam:
    """Adam (Kingma & Ba 2015) with torch's defaults, step for step the arithmetic of
    ``torch.optim.Adam(params, lr, foreach=False)`` (its single-tensor path; the suite checks
    the two give the same weights to the bit). For the de novo pretraining that every
    ``tdcr run`` without weights does: torch.optim's first call imports ``torch._dynamo``
    (measured 2.7 s of a 6.6 s start) only to switch it off.

    Per parameter, with gradient g at step t:
        m <- b1 m + (1 - b1) g            (lerp)
        v <- b2 v + (1 - b2) g^2
        p <- p - lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)
    """

    def __init__(self, params, lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.params = [p for p in params if p.requires_grad]
        self.lr, (self.beta1, self.beta2), self.eps = lr, betas, eps
        self.m = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.v = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.t = torch.tensor(0.0)  # float32, as torch keeps its step count

    def zero_grad(self, set_to_none: bool = False) -> None:
        """Zero the gradients in place (``set_to_none``: drop them instead)."""
        for p in self.params:
            if p.grad is not None:
                if set_to_none:
                    p.grad = None
                else:
                    p.grad.zero_()

    @torch.no_grad()
    def step(self) -> None:
        """One Adam step on every parameter that has a gradient."""
        self.t += 1
        t = self.t.item()
        b1, b2 = self.beta1, self.beta2
        step_size = self.lr / (1 - b1 ** t)
        bias2_sqrt = (1 - b2 ** t) ** 0.5
        for p, m, v in zip(self.params, self.m, self.v, strict=True):
            g = p.grad
            if g is None:
                continue
            m.lerp_(g, 1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            denom = (v.sqrt() / bias2_sqrt).add_(self.eps)
            p.addcdiv_(m, denom, value=-step_size)


def train(model: FlatModule, train_set: Dataset, test_set: Dataset | None = None,
          config: TrainConfig = TrainConfig(), progress: bool = True,
          on_epoch: Callable[[int, float, float], None] | None = None,
          label: str = "", fine_epochs: int = 0, evals_per_epoch: int = 10) -> History:
    """Train ``model`` in place with MAPE loss; returns the loss history (percent).

    The test loss is evaluated after every epoch (NaN when no test set); ``on_epoch(epoch,
    train_loss, test_loss)`` is called after each epoch. ``progress`` shows a rich progress bar.
    During the first ``fine_epochs`` epochs the test loss is also sampled ``evals_per_epoch``
    times per epoch into ``History.fine`` (fast convergence resolved below one epoch).
    """
    torch.manual_seed(config.seed)
    gen = torch.Generator().manual_seed(config.seed)
    x, y = to_tensors(train_set)
    test = to_tensors(test_set) if test_set is not None and len(test_set) else None
    opt = _optimiser(model, config.lr)
    hist = History(config=asdict(config))

    def record(epoch: int) -> None:
        tr = evaluate(model, (x, y))
        te = evaluate(model, test) if test is not None else float("nan")
        hist.train_loss.append(tr)
        hist.test_loss.append(te)
        if on_epoch is not None:
            on_epoch(epoch, tr, te)

    record(0)
    if test is not None and fine_epochs > 0:
        hist.fine.append((0.0, hist.test_loss[0]))
    bar = _Bar(progress, config.epochs, label or type(model).__name__)
    with bar:
        for epoch in range(config.epochs):
            for g in opt.param_groups:
                g["lr"] = config.lr_at(epoch)
            fine = test is not None and epoch < fine_epochs

            def sample(frac: float, epoch: int = epoch) -> None:
                hist.fine.append((epoch + frac, evaluate(model, test)))  # type: ignore[arg-type]

            _epoch(model, opt, x, y, config.batch_size, gen,
                   checkpoints=evals_per_epoch if fine else 1,
                   at_checkpoint=sample if fine else None)
            record(epoch + 1)
            if fine:
                hist.fine.append((float(epoch + 1), hist.test_loss[-1]))
            bar.advance(hist.train_loss[-1], hist.test_loss[-1])
    return hist


class _Bar:
    """A rich progress bar, or nothing."""

    def __init__(self, enabled: bool, total: int, label: str) -> None:
        self.enabled = enabled and total > 0
        self.total = total
        self.label = label
        self._progress = None
        self._task = None

    def __enter__(self) -> _Bar:
        if self.enabled:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeRemainingColumn,
            )

            self._progress = Progress(TextColumn("{task.description}"), BarColumn(),
                                      MofNCompleteColumn(), TextColumn("{task.fields[loss]}"),
                                      TimeRemainingColumn(), transient=True)
            self._progress.__enter__()
            self._task = self._progress.add_task(self.label, total=self.total, loss="")
        return self

    def advance(self, train_loss: float, test_loss: float) -> None:
        if self._progress is not None:
            self._progress.update(self._task, advance=1,
                                  loss=f"train {train_loss:.3f} %  test {test_loss:.3f} %")

    def __exit__(self, *exc: object) -> None:
        if self._progress is not None:
            self._progress.__exit__(None, None, None)


def pretrain_cc(model: FlatModule, rig: RigConfig, config: TrainConfig = TrainConfig(),
                n: int = 100) -> float:
    """Sec. 3.1.1: one epoch on ``n`` constant-curvature pairs; returns their MAPE after it."""
    cc = cc_pretraining_set(rig, n=n, seed=config.seed)
    x, y = to_tensors(cc)
    gen = torch.Generator().manual_seed(config.seed)
    opt = PlainAdam(model.parameters(), config.lr)
    _epoch(model, opt, x, y, config.batch_size, gen)
    return evaluate(model, (x, y))


def pretrain_de_novo(rig: RigConfig, seed: int = 0, model_name: str = DEFAULT_INVERSE_MODEL
                     ) -> tuple[FlatModule, float]:
    """The paper's de novo start (sec. 3.1.1): a new CCMINN (or, for the baseline, the FNN)
    trained one epoch on 100 CC samples.

    One sample per step (Adam 1e-3): a batch of 32 would leave 4 steps, too few to move the
    network near the CC model (measured: MAPE 3.1 % with 32, 1.0 % with 1). Returns the model
    and its MAPE (%) on those samples.
    """
    from controller.models import make_inverse_model

    torch.manual_seed(seed)
    model = make_inverse_model(model_name, rig.robot.length_mm, rig.robot.tendon_radius_mm,
                               seed=seed)
    loss = pretrain_cc(model, rig, TrainConfig(seed=seed, batch_size=1, lr=1e-3))
    return model, loss


def main(argv: Sequence[str] | None = None) -> int:
    """Command line: train one inverse model and save its weights (safetensors)."""
    ap = argparse.ArgumentParser(prog="python -m calibration.train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", required=True, type=Path, help="dataset .npz (see datasets.py)")
    ap.add_argument("--rig", type=Path, default=None, help="rig file (default: shipped rig)")
    ap.add_argument("--model", default=DEFAULT_INVERSE_MODEL, choices=tuple(INVERSE_MODELS))
    ap.add_argument("--epochs", type=int, default=TrainConfig.epochs)
    ap.add_argument("--batch-size", type=int, default=TrainConfig.batch_size)
    ap.add_argument("--lr", type=float, default=TrainConfig.lr)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pretrain", action="store_true", help="one CC pretraining epoch first")
    ap.add_argument("--out", type=Path, required=True, help="weights file to write")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)  # a ~700-parameter net: threads only add overhead
    rig = load_rig(args.rig)
    ds = Dataset.load(args.dataset)
    ds.check_rig(rig)
    tr, te = ds.split()
    cfg = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, seed=args.seed)
    model = make_inverse_model(args.model, rig.robot.length_mm, rig.robot.tendon_radius_mm,
                               seed=args.seed)
    if args.pretrain:
        print(f"CC pretraining: MAPE {pretrain_cc(model, rig, cfg):.3f} %")
    hist = train(model, tr, te, cfg, progress=not args.no_progress, label=args.model)
    save_weights(args.out, model, extra={
        "dataset": str(args.dataset), "epochs": cfg.epochs, "seed": cfg.seed,
        "final_train_mape_pct": f"{hist.train_loss[-1]:.5f}",
        "final_test_mape_pct": f"{hist.test_loss[-1]:.5f}"})
    print(f"{args.model}: MAPE before {hist.test_loss[0]:.3f} %, after {cfg.epochs} epochs "
          f"train {hist.train_loss[-1]:.4f} %, test {hist.test_loss[-1]:.4f} %; "
          f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

