"""One online-learning update on a data cache pool (Duan et al. 2025, sec. 2.3), in-process.

The learner process (``controller.learning.learner``) runs a :class:`Trainer`; it is separate so
that the update and its validation can be tested and measured without processes.

An update: the released tendon's cable length of each antagonistic pair is replaced by its
partner's mirror (:func:`antagonist_targets`, ``released_target = "antagonist"``), then
``epochs_per_update`` shuffled passes over the pool in minibatches of ``batch_size``, MAPE loss (eq.
10), FTRL-Proximal steps (``controller.learning.ftrl``) on the model's flat weight vector. How the
steps are taken (docs/controller.md, "Precision at the switch"): with ``fresh_accumulator`` FTRL's
accumulator restarts at every update, so its AdaGrad decay is a step-size schedule within the
update; FTRL is fed the gradients smoothed with ``momentum``; the candidate is the mean of the
iterates of the last ``average_share`` of the steps (online-to-batch conversion). A full-batch
update of a CCMINN runs compiled (``controller.learning.ccminn_fit``) and, when the pool lies within
``refine_below_mm`` of the current weights, its candidate is refined by ``refine_iterations``
L-BFGS iterations on the pool's squared length error (beyond the paper: FTRL alone leaves the
fit of a pool, and so the tracking, at ~0.1 mm of cable, ~1.2 mm at the tip; docs/controller.md,
"The refinement after FTRL"). The candidate is then validated
(:func:`validate_candidate`); a refused candidate is rolled back and FTRL is warm-started again
from the kept weights.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from controller.learning.ccminn_fit import fit_full_batch, refine_lbfgs, warm_up
from controller.learning.ccminn_grad import CCMINNGrad
from controller.learning.ftrl import FtrlParams, FtrlProximal
from controller.model_names import DEFAULT_INVERSE_MODEL
from controller.models import CCMINN, make_inverse_model

__all__ = [
    "DEFAULT_AVERAGE_SHARE",
    "DEFAULT_FRESH_ACCUMULATOR",
    "DEFAULT_LIMIT_MARGIN_MM",
    "DEFAULT_MOMENTUM",
    "REGION_GRID",
    "RELEASED_TARGETS",
    "Trainer",
    "TrainerSpec",
    "UpdateResult",
    "antagonist_targets",
    "mape",
    "pulled_errors_mm",
    "tip_region",
    "travel_violation",
    "validate_candidate",
]

#: largest difference (mm) between the numpy CCMINN forward and the model's own before the
#: trainer stops trusting the numpy gradient and uses autograd
FAST_PATH_TOLERANCE_MM = 1e-3

#: slack on the tendon limits when checking a candidate's outputs on the pool (mm); rig field
#: wanted: learning.limit_margin_mm
DEFAULT_LIMIT_MARGIN_MM = 0.5


#: share of an update's FTRL steps, counted from its end, whose iterates are averaged into the
#: candidate (online-to-batch conversion; 0: the last iterate). Rig field wanted:
#: learning.average_share. Measured with benchmarks.online_replica: see docs/controller.md
DEFAULT_AVERAGE_SHARE = 0.5
#: smoothing of the gradients fed to FTRL, g~ = mu g~ + (1 - mu) g (heavy-ball momentum; 0: raw
#: gradients). Rig field wanted: learning.momentum
DEFAULT_MOMENTUM = 0.9
#: every update restarts FTRL's accumulator at initial_accumulator_value (steps then shrink
#: within an update, like a step-size schedule, rather than over the run). Rig field wanted:
#: learning.fresh_accumulator
DEFAULT_FRESH_ACCUMULATOR = True


#: L-BFGS pairs kept by the refinement after the FTRL steps (``TrainerSpec.refine_iterations``)
REFINE_HISTORY = 50


#: what a released tendon's cable length in the pool is trained towards: "antagonist" (the
#: mirror of its pulled partner, see antagonist_targets) or "encoder" (its measured length)
RELEASED_TARGETS = ("antagonist", "encoder")

#: antagonistic tendon pairs (0-based): tendons 1/3 and 2/4 sit at 180 deg from each other
ANTAGONIST_PAIRS = ((0, 2), (1, 3))


def antagonist_targets(lengths_mm: np.ndarray, s_mm: float) -> np.ndarray:
    """Pool targets with each pair's released tendon set to the mirror of its pulled partner.

    ``lengths_mm`` (n, 4): cable lengths l_i in mm from the encoders. In each antagonistic pair
    the longer cable is the released one; its target becomes l_rel = 2 s - l_pulled (eq. (1):
    delta_3 = -delta_1, i.e. module positions p_rel = -p_pulled). The pulled tendons are kept as
    measured. Returns a new float64 array; a pair of equal lengths is left as it is.

    Why: a released tendon is slack, the tip does not depend on its length, so its encoder
    reading is just what the model commanded. Trained on that, its outputs have no target but
    their own past; they drift (to the travel limits), and through the shared layers they
    disturb the pulled outputs: online learning stalled at ~3 % RMVDPE. The pulled tendon
    carries its own stretch, so p_rel = -p_pulled releases at least as far as the geometry needs
    and the released tendon stays slack.
    """
    lengths = np.array(lengths_mm, dtype=np.float64)
    if lengths.ndim != 2 or lengths.shape[1] != 4:
        raise ValueError(f"cable lengths must have shape (n, 4), got {lengths.shape}")
    out = lengths.copy()
    for i, j in ANTAGONIST_PAIRS:
        a, b = lengths[:, i], lengths[:, j]
        out[:, i] = np.where(a > b, 2.0 * s_mm - b, a)
        out[:, j] = np.where(b > a, 2.0 * s_mm - a, b)
    return out


def pulled_errors_mm(pred_mm: np.ndarray, target_mm: np.ndarray) -> np.ndarray:
    """Errors pred - target (mm) of the pulled (shorter) tendon of each antagonistic pair,
    (2 n,): the released one is slack and does not move the tip."""
    err = pred_mm - target_mm
    return np.concatenate([np.where(target_mm[:, i] < target_mm[:, j], err[:, i], err[:, j])
                           for i, j in ANTAGONIST_PAIRS])


def mape(pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """Eq. (10): 100/n sum |pred - true| / |true| over all entries (percent)."""
    return 100.0 * torch.mean(torch.abs(pred - true) / torch.abs(true))


@dataclass(frozen=True)
class TrainerSpec:
    """What an online update needs; picklable (it is handed to the spawned learner).

    Lengths in mm; travel limits on the module position the loop commands,
    p = zero + s - l (+ = pulled in; ``controller.loop.control_loop.positions_from_lengths``),
    as the drives' ``position_min_mm`` / ``position_max_mm``; ``zero_mm`` the calibration's
    zero (the learner is told it with ``LearnerHandle.set_zero_mm`` when it comes later).
    """

    model_name: str
    s_mm: float
    D_mm: float
    tendon_min_mm: float
    tendon_max_mm: float
    ftrl: FtrlParams = field(default_factory=FtrlParams)
    epochs_per_update: int = 20
    batch_size: int = 10
    limit_margin_mm: float = DEFAULT_LIMIT_MARGIN_MM
    released_target: str = "antagonist"
    average_share: float = DEFAULT_AVERAGE_SHARE
    momentum: float = DEFAULT_MOMENTUM
    fresh_accumulator: bool = DEFAULT_FRESH_ACCUMULATOR
    refine_iterations: int = 0
    refine_below_mm: float = math.inf
    #: the desired path (m, 2) x, y mm the model is applied on (the run's trajectory points);
    #: a candidate whose outputs there leave the modules' travel is not taken. Without a path
    #: (a stream) the region of an update's tips stands for it (:func:`tip_region`)
    path_xy: tuple[tuple[float, float], ...] = ()
    #: earlier pools trained again with each new one (0: the new pool alone, the paper's
    #: update); a full-batch update (batch_size >= a pool) then takes them all at once. Not
    #: taken from the rig by from_rig: ``learning.replay_pools`` is for open paths and
    #: streams, whose runner passes it (tdcr run)
    replay_pools: int = 0
    seed: int = 0
    zero_mm: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if len(self.zero_mm) != 4 or not all(math.isfinite(z) for z in self.zero_mm):
            raise ValueError(f"zero_mm = {self.zero_mm!r} must be 4 finite module positions (mm)")
        if self.epochs_per_update < 1:
            raise ValueError(f"epochs_per_update = {self.epochs_per_update} must be >= 1")
        if self.refine_iterations < 0:
            raise ValueError(f"refine_iterations = {self.refine_iterations} must be >= 0")
        if not self.refine_below_mm >= 0:
            raise ValueError(f"refine_below_mm = {self.refine_below_mm} must be >= 0")
        if self.batch_size < 1:
            raise ValueError(f"batch_size = {self.batch_size} must be >= 1")
        if self.replay_pools < 0:
            raise ValueError(f"replay_pools = {self.replay_pools} must be >= 0")
        if not self.tendon_min_mm < self.tendon_max_mm:
            raise ValueError(f"tendon limits [{self.tendon_min_mm}, {self.tendon_max_mm}] mm "
                             "must satisfy min < max")
        if not (self.limit_margin_mm >= 0 and math.isfinite(self.limit_margin_mm)):
            raise ValueError(f"limit_margin_mm = {self.limit_margin_mm} must be >= 0")
        if not 0.0 <= self.average_share <= 1.0:
            raise ValueError(f"average_share = {self.average_share!r} must be in [0, 1] "
                             "(share of an update's steps whose iterates are averaged)")
        if not 0.0 <= self.momentum < 1.0:
            raise ValueError(f"momentum = {self.momentum!r} must be in [0, 1)")
        if self.released_target not in RELEASED_TARGETS:
            raise ValueError(f"released_target = {self.released_target!r} must be one of "
                             f"{', '.join(RELEASED_TARGETS)}")

    @classmethod
    def from_rig(cls, rig: object, model_name: str = DEFAULT_INVERSE_MODEL, **overrides: object
                 ) -> TrainerSpec:
        """From a ``RigConfig``: geometry, safety limits, the learning section."""
        lc = rig.learning  # type: ignore[attr-defined]
        kw: dict[str, object] = {
            "model_name": model_name,
            "s_mm": float(rig.robot.length_mm),  # type: ignore[attr-defined]
            "D_mm": float(rig.robot.tendon_radius_mm),  # type: ignore[attr-defined]
            # a candidate is refused beyond the modules' travel; within it the loop's safety
            # filter clamps to the tendon limits. Refusing at the tendon limits froze learning:
            # the released (slack) tendons' outputs are not seen in the tip, drift, and every
            # later candidate was refused (measured with a replica of the loop on the plant)
            "tendon_min_mm": float(rig.drives.position_min_mm),  # type: ignore[attr-defined]
            "tendon_max_mm": float(rig.drives.position_max_mm),  # type: ignore[attr-defined]
            "ftrl": FtrlParams.from_config(lc),
            "epochs_per_update": int(lc.epochs_per_update),
            "batch_size": int(lc.batch_size),
            "limit_margin_mm": float(lc.limit_margin_mm),
            "released_target": str(lc.released_target),
            "average_share": float(lc.average_share),
            "momentum": float(lc.momentum),
            "fresh_accumulator": bool(lc.fresh_accumulator),
            "refine_iterations": int(lc.refine_iterations),
            "refine_below_mm": float(lc.refine_below_mm),
        }
        kw.update(overrides)
        return cls(**kw)  # type: ignore[arg-type]


@dataclass
class UpdateResult:
    """Outcome of one update. Losses: MAPE (%) on the pool before and after."""

    accepted: bool
    reason: str  # "" when accepted
    loss_before: float
    loss_after: float
    elapsed_ms: float
    steps: int
    #: L-BFGS iterations run after the FTRL steps (0: none, see TrainerSpec.refine_below_mm)
    refined: int = 0
    #: the pool's error before the update: mean |error| of the pulled tendons x s / 2D (mm)
    pool_tip_error_mm: float = math.nan
    #: the refinement's result left the travel where the robot is driven (the desired path, or
    #: a stream's tip region): FTRL's candidate was taken
    refine_refused: bool = False


def travel_violation(pred_mm: np.ndarray, spec: TrainerSpec) -> str:
    """Why cable lengths ``pred_mm`` (n, 4, finite) leave the modules' travel ("" if they do
    not): a module position zero + s - l (what the loop would command) beyond the limits by
    more than ``limit_margin_mm``."""
    p = np.asarray(spec.zero_mm) + (spec.s_mm - pred_mm)
    lo, hi = float(p.min()), float(p.max())
    m = spec.limit_margin_mm
    if lo < spec.tendon_min_mm - m or hi > spec.tendon_max_mm + m:
        return (f"outputs outside the tendon limits: module positions [{lo:.2f}, {hi:.2f}] mm, "
                f"limits [{spec.tendon_min_mm:g}, {spec.tendon_max_mm:g}] mm")
    return ""


#: grid points per axis over the bounding box of a stream's tips (:func:`tip_region`)
REGION_GRID = 12


def tip_region(points_mm: np.ndarray, n: int = REGION_GRID) -> np.ndarray:
    """Where a stream drives the robot, as far as its pools tell (m, 2) x, y mm: the points
    (the pools' tips and the targets sent meanwhile) and an n x n grid over their bounding
    box, kept inside their convex hull.

    Why the targets: early on the tip misses them by centimetres, and a candidate fitted on
    the tips alone asked for more than the travel at the targets that came next (a 3:2
    Lissajous stream: tips in y <= 1 mm of a figure over y +-30 mm; tests/test_igtl_run.py).
    Why the hull: a pool covers part of a figure, and the targets still to come lie between
    the places it visited. Collinear or fewer than 3 points: the points alone."""
    pts = np.asarray(points_mm, dtype=np.float64)[:, :2]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if len(pts) < 3 or np.any(hi - lo < 1e-6):
        return pts
    from scipy.spatial import ConvexHull, QhullError

    try:
        eq = ConvexHull(pts).equations  # rows (a, b, c): a x + b y + c <= 0 inside
    except QhullError:  # collinear
        return pts
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n))
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    inside = np.all(grid @ eq[:, :2].T + eq[:, 2] <= 1e-9 * float(np.max(hi - lo)), axis=1)
    return np.vstack([pts, grid[inside]])


def validate_candidate(weights: np.ndarray, pred_mm: np.ndarray, loss_before: float,
                       loss_after: float, spec: TrainerSpec) -> str:
    """Why a candidate must be refused ("" if it is fine).

    ``weights``: candidate flat vector; ``pred_mm``: its cable lengths (n, 4) on the pool's tips;
    refused if anything is not finite, a module position s - l leaves the tendon limits by more
    than ``limit_margin_mm``, or the loss on the pool is worse than the current weights'.
    """
    if not np.all(np.isfinite(weights)):
        return "non-finite weights"
    if not np.all(np.isfinite(pred_mm)) or not math.isfinite(loss_after):
        return "non-finite outputs on the pool"
    travel = travel_violation(pred_mm, spec)
    if travel:
        return travel
    if not loss_after <= loss_before:
        return f"pool loss rose from {loss_before:.4f} % to {loss_after:.4f} %"
    return ""


class Trainer:
    """A model, its FTRL state and the update; weights start from ``weights`` (flat, float32)."""

    def __init__(self, spec: TrainerSpec, weights: np.ndarray) -> None:
        self.spec = spec
        self.model = make_inverse_model(spec.model_name, spec.s_mm, spec.D_mm, seed=spec.seed)
        self.model.set_flat(weights)
        self.model.train()
        self._flat = self.model.flat.detach().numpy()  # shares memory with the parameters
        self.ftrl = FtrlProximal(self._flat, spec.ftrl)
        self._rng = np.random.default_rng(spec.seed)
        self.updates = 0
        # numpy loss and gradient for CCMINN (see controller.learning.ccminn_grad), else autograd
        self._fast = CCMINNGrad(self.model, self._flat) if isinstance(self.model, CCMINN) \
            else None
        self.fast_path_failures = 0
        self._avg = np.zeros(self._flat.shape[0], dtype=np.float64)  # iterate mean of an update
        self._mom = np.zeros(self._flat.shape[0], dtype=np.float64)  # smoothed gradient
        self._unrefined = np.zeros(self._flat.shape[0], dtype=np.float64)  # FTRL's candidate
        self._path = None  # the desired path's prepared inputs, for the travel check
        # the last replay_pools pools (tips, lengths, sent targets), trained again with each
        self._replay: collections.deque[tuple[np.ndarray, np.ndarray, np.ndarray]] = \
            collections.deque(maxlen=spec.replay_pools)
        self._pools_in_update = 1  # pools the current update trains on
        if self._fast is not None:
            if spec.path_xy:
                self._path = self._fast.inputs(np.asarray(spec.path_xy, dtype=np.float64))
            warm_up()  # compile (or load) the update kernel now, not in the first update

    @property
    def weights(self) -> np.ndarray:
        """The current (last accepted) weights, float32 copy."""
        return self._flat.copy()

    def loss(self, x: torch.Tensor, y: torch.Tensor) -> tuple[float, np.ndarray]:
        """(MAPE %, predictions (n, 4) mm) of the current weights on tips x (n, 2), lengths y."""
        with torch.no_grad():
            pred = self.model(x)
            return float(mape(pred, y)), pred.numpy().copy()

    def adopt(self, weights: np.ndarray) -> None:
        """Make ``weights`` (n_params) the current weights, FTRL warm-started there (weights
        set from outside, e.g. an experiment's refinement of an update's result)."""
        self._flat[:] = weights
        self.ftrl.warm_start(self._flat)

    def set_zero_mm(self, zero_mm: tuple[float, ...]) -> None:
        """The calibration's zero (mm) for the travel check of later candidates."""
        self.spec = dataclasses.replace(self.spec, zero_mm=tuple(float(z) for z in zero_mm))

    def reset_accumulator(self) -> None:
        """Restart FTRL's accumulator (bigger steps again, e.g. after the plant changed); the
        replayed pools, of the plant before, are dropped."""
        self.ftrl.reset(self._flat)
        self._replay.clear()

    def _compiled_ok(self, n: int) -> bool:
        """True when the update can run in ``controller.learning.ccminn_fit``'s compiled loop."""
        return (self._fast is not None and self._batch_size() >= n
                and self.spec.ftrl.lr_power == -0.5)

    def _batch_size(self) -> int:
        """The minibatch of this update: ``batch_size`` per pool it trains on (a full-batch
        update stays one batch with replayed pools)."""
        return self.spec.batch_size * self._pools_in_update

    def _train(self, x: torch.Tensor, y: torch.Tensor, X: np.ndarray | None,
               k: np.ndarray | None, refine: int = 0) -> tuple[int, int]:
        """The steps of one update; returns (FTRL steps, refinement iterations run). Leaves
        the candidate in the flat buffer: the mean of the last ``average_share`` of the FTRL
        iterates, or the last one when that share holds no step. Minibatch gradients are
        smoothed with ``momentum``. On the compiled path the candidate is then refined by up
        to ``refine`` L-BFGS iterations on the pool's squared length error
        (``controller.learning.ccminn_fit.refine_lbfgs``); the minibatch and autograd paths
        (other step
        sizes, the FNN) take FTRL's candidate."""
        spec = self.spec
        n = x.shape[0]
        bs = self._batch_size()
        total = spec.epochs_per_update * -(-n // bs)
        first_avg = total - round(spec.average_share * total)  # 0-based step index
        mu = spec.momentum
        avg = self._avg
        if spec.fresh_accumulator:
            self.ftrl.reset(self._flat)
        if self._compiled_ok(n):
            w, accum, linear = self.ftrl.arrays()
            prm = self.ftrl.params
            yn = y.numpy().astype(np.float64)
            count = fit_full_batch(w, accum, linear, self._fast.hidden, X, k, yn,  # type: ignore
                                   spec.s_mm, total, mu, first_avg, prm.alpha, prm.l1,
                                   prm.l2_eff, prm.max_accum, avg)
            self.ftrl.steps += total
            cand = avg if count else w
            done = 0
            if refine:
                self._unrefined[:] = cand
                done = refine_lbfgs(cand, self._fast.hidden, X, k, yn,  # type: ignore[union-attr]
                                    spec.s_mm, refine, REFINE_HISTORY)
            self._flat[:] = cand
            return total, done
        model = self.model
        fast = self._fast
        yn = y.numpy().astype(np.float64)
        avg[:] = 0.0
        m = self._mom
        m[:] = 0.0
        steps = 0
        for _ in range(spec.epochs_per_update):
            perm = self._rng.permutation(n)
            for i in range(0, n, bs):
                idx = perm[i:i + bs]
                if fast is not None:
                    fast.loss_and_grad(X[idx], k[idx], yn[idx])  # type: ignore[index]
                    grad = fast.grad
                else:
                    model.zero_grad(set_to_none=True)
                    ti = torch.from_numpy(idx)
                    mape(model(x[ti]), y[ti]).backward()
                    grad = model.grad_vector()
                if mu > 0:
                    m *= mu
                    m += (1.0 - mu) * grad
                    grad = m
                self._flat[:] = self.ftrl.step(grad)
                if steps >= first_avg:
                    avg += self._flat
                steps += 1
        if steps > first_avg:
            self._flat[:] = avg / (steps - first_avg)
        return steps, 0

    def _travel_where_driven(self, region_xy: np.ndarray | None) -> str:
        """Why the current flat weights' outputs leave the modules' travel (+
        ``limit_margin_mm``) where the robot is driven ("" if they do not): on
        ``spec.path_xy``, else on ``region_xy`` (a stream's :func:`tip_region`, x, y mm)."""
        if self._path is not None and self._fast is not None:
            pred = self._fast.forward(*self._path)
            where = "on the desired path"
        elif region_xy is not None:  # given by update only without a path
            with torch.no_grad():
                pred = self.model(torch.as_tensor(region_xy, dtype=torch.float32)).numpy()
            where = "over the stream's tips and targets"
        else:
            return ""
        if not np.all(np.isfinite(pred)):
            return f"non-finite outputs {where}"
        travel = travel_violation(pred, self.spec)
        return f"{travel} {where}" if travel else ""

    def pool_tip_error_mm(self, pred_mm: np.ndarray, targets_mm: np.ndarray) -> float:
        """How far the current weights are from a pool, as a tip distance (mm): the mean
        |error| of the pulled tendons (:func:`pulled_errors_mm`) times s / 2D (a cable length
        error moves the tip about that many times as far)."""
        err = np.mean(np.abs(pulled_errors_mm(pred_mm, targets_mm)))
        return float(err) * self.spec.s_mm / (2.0 * self.spec.D_mm)

    def targets(self, lengths_mm: np.ndarray) -> np.ndarray:
        """The cable lengths (n, 4) mm an update trains towards (``spec.released_target``)."""
        if self.spec.released_target == "antagonist":
            return antagonist_targets(lengths_mm, self.spec.s_mm)
        return np.asarray(lengths_mm)

    def update(self, tips_mm: np.ndarray, lengths_mm: np.ndarray,
               sent_xy_mm: np.ndarray | None = None) -> UpdateResult:
        """Train on one pool: tips (n, 2) x, y mm in frame B, cable lengths (n, 4) mm from the
        encoders (released tendons' targets per ``spec.released_target``); losses in the result
        are on those targets. ``sent_xy_mm`` (n, 2): the targets in force, x, y mm in B (default:
        the tips); without ``spec.path_xy`` the candidate must keep the travel over them and
        the tips (:func:`tip_region`)."""
        t0 = time.perf_counter()
        n_pool = np.shape(tips_mm)[0]
        if sent_xy_mm is None:
            sent_xy_mm = np.asarray(tips_mm)[:, :2]
        if n_pool != np.shape(lengths_mm)[0] or np.shape(lengths_mm)[1:] != (4,) \
                or n_pool == 0 or np.shape(sent_xy_mm) != (n_pool, 2):
            raise ValueError(f"pool needs tips (n, 2), lengths (n, 4) and sent targets (n, 2), "
                             f"got {np.shape(tips_mm)}, {np.shape(lengths_mm)} and "
                             f"{np.shape(sent_xy_mm)}")
        if self.spec.replay_pools:  # the earlier pools again, then this one kept for later
            past = list(self._replay)
            self._replay.append((np.array(tips_mm[:, :2], dtype=np.float64),
                                 np.array(lengths_mm, dtype=np.float64),
                                 np.array(sent_xy_mm, dtype=np.float64)))
            self._pools_in_update = len(past) + 1
            if past:
                tips_mm = np.vstack([p[0] for p in past] + [tips_mm[:, :2]])
                lengths_mm = np.vstack([p[1] for p in past] + [lengths_mm])
                sent_xy_mm = np.vstack([p[2] for p in past] + [sent_xy_mm])
        x = torch.as_tensor(np.ascontiguousarray(tips_mm[:, :2], dtype=np.float32))
        y = torch.as_tensor(np.ascontiguousarray(self.targets(lengths_mm), dtype=np.float32))
        loss0, pred0 = self.loss(x, y)
        kept = self._flat.copy()
        fast = self._fast
        X = k = None
        if fast is not None:
            X, k = fast.inputs(tips_mm)
            if not np.allclose(fast.forward(X, k), pred0, rtol=0.0,
                               atol=FAST_PATH_TOLERANCE_MM, equal_nan=True):
                self.fast_path_failures += 1
                self._fast = None
        with np.errstate(all="ignore"):  # a non-finite candidate is refused below
            tip_err = self.pool_tip_error_mm(pred0, y.numpy())
            refine = self.spec.refine_iterations if tip_err < self.spec.refine_below_mm else 0
            steps, refined = self._train(x, y, X, k, refine)
            region = None if self.spec.path_xy else tip_region(
                np.vstack([np.asarray(tips_mm)[:, :2], sent_xy_mm]))
            travel = self._travel_where_driven(region)
            refused = bool(refined) and bool(travel)
            if refused:  # a close fit of a far pool can extrapolate out of the travel
                self._flat[:] = self._unrefined
                refined = 0
                travel = self._travel_where_driven(region)  # now FTRL's candidate's
            cand = self._flat.copy()
            loss1, pred = self.loss(x, y)
            reason = validate_candidate(cand, pred, loss0, loss1, self.spec) or travel
        if not reason and self.spec.average_share > 0:
            # FTRL's own iterate is the last one: z is re-derived so that it returns the
            # candidate, and the next update starts there
            self.ftrl.warm_start(cand)
        if reason:
            self._flat[:] = kept
            if np.all(np.isfinite(self.ftrl.accum)):
                self.ftrl.warm_start(kept)
            else:  # an infinite gradient poisoned the accumulator
                self.ftrl.reset(kept)
        self.updates += 1
        return UpdateResult(accepted=not reason, reason=reason, loss_before=loss0,
                            loss_after=loss1, elapsed_ms=(time.perf_counter() - t0) * 1e3,
                            steps=steps, refined=refined, pool_tip_error_mm=tip_err,
                            refine_refused=refused)
