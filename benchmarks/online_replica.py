"""Online learning on the plant without processes: RMVDPE per loop, per released-tendon target.

A replica of the learning in ``tdcr run`` (Duan et al. 2025, sec. 2.3 / 3.1.1), in one process:
the one-epoch CC-pretrained default CCMINN (``calibration.train.pretrain_de_novo``); per loop the
model's cable lengths for the loop's points -> module positions (clamped to the safety limits)
-> ``Plant.move_to`` point after point -> measured tip (tracker noise) and encoder lengths ->
one ``Trainer.update`` (the project's FTRL learner, rig defaults) on that pool of one loop.
There is no Kalman filter, drive dynamics or clock: it measures the learning dynamics, fast
(~0.5 s per loop), so that settings can be compared on several trajectories and payloads.

RMVDPE of a loop: mean x-y distance between the desired points and the measured tip at each
point, in percent of the robot length, for the weights the loop ran with (before its update).

What it measures with: as the controller does, by default. It first calibrates the rig on
``tdcr sim`` (pre-flight, zeroing and the registration sweep in lockstep,
:func:`calibrate_on_sim`, ~15 s), or takes ``--calibration PATH`` (a ``tdcr calibrate`` /
``tdcr experiment`` result), and measures with the calibrated zero, the module positions as the
encoders count them, and the tip from the marker's pose in the tracker frame T through the
calibration's registration and marker offset (``calibration.registration.tip_in_base``).
``--truth`` measures with the simulator's truth instead (the plant's true zero ``zero_mm``, its
exact module positions, its true tip in B plus noise), which no controller has: for comparing
only, never for tuning.

With ``freeze_below_pct`` (the command line's default, the monitor's threshold - band = 0.9 %)
the run follows the paper's protocol (sec. 3.1.1): learning until a loop's RMVDPE is below it
(that loop's pool still trains, as in the loop), then the model is frozen and the remaining
loops are the open-loop application run. ``--learning proposed`` runs the learning settings
measured in docs/controller.md (:data:`PROPOSED_LEARNING`) instead of the rig file's.

    python -m benchmarks.online_replica --json PATH [--loops 8] [--seeds 3] [--quick]
        [--learning rig|proposed|both] [--refine-iterations N] [--calibration PATH | --truth]

With both settings it prints "proposed vs before" case by case (last loop, ratio, switch loops,
application RMVDPE) beside :data:`LAST_LOOP_RATIO_REFERENCE`; the reference's case is
``--quick --loops 6 --refine-iterations 0``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from benchmarks.report import write_json
from calibration.result import CalibrationResult
from calibration.train import pretrain_de_novo
from controller.learning.online_training import Trainer, TrainerSpec
from controller.rig_config import RigConfig, load_rig
from controller.trajectories import make_trajectory
from simulator.plant import Plant

__all__ = ["BEFORE_SPEC", "LAST_LOOP_RATIO_REFERENCE", "PAPER_TABLE2", "PAYLOADS",
           "PROPOSED_LEARNING", "ReplicaResult", "calibrate_on_sim", "loops_to", "main",
           "proposed_rig", "proposed_vs_before", "run_replica"]

#: Duan et al. 2025, Table 2 (CCMINN, free space): first and last loop RMVDPE (%)
PAPER_TABLE2 = {
    "circle": {"FRMVDPE": 9.27, "LRMVDPE": 0.57},
    "rectangle": {"FRMVDPE": 11.40, "LRMVDPE": 0.94},
    "triangle": {"FRMVDPE": 9.47, "LRMVDPE": 0.69},
}
#: learning settings (rig ``[learning]`` values) measured here to reach < 0.5 % RMVDPE after the
#: switch: full-batch updates of 500 FTRL steps, alpha 1e-3, beta 0 and a fresh accumulator of
#: 1e-8 per update (TrainerSpec.fresh_accumulator), momentum 0.9, iterates of the last half
#: averaged (TrainerSpec.average_share); see docs/controller.md
PROPOSED_LEARNING = {"ftrl_alpha": 1e-3, "ftrl_beta": 0.0, "ftrl_initial_accum": 1e-8,
                     "epochs_per_update": 500, "batch_size": 100}
#: TrainerSpec fields that restore the update as it was before PROPOSED_LEARNING was measured
#: (last FTRL iterate, raw minibatch gradients, one accumulator over the whole run, no L-BFGS
#: refinement)
BEFORE_SPEC = {"average_share": 0.0, "momentum": 0.0, "fresh_accumulator": False,
               "refine_iterations": 0}
#: proposed / before RMVDPE of the last loop (loop 6) on the circle, free space, seed 0, FTRL
#: alone (``--refine-iterations 0``), where the comparison was first measured (and asserted by a
#: test, until issue 16: the figure moves with the CPU's code paths, docs/models.md
#: "Reproducibility across CPUs"): "25 % better"
LAST_LOOP_RATIO_REFERENCE = 0.75
#: payload cases: (grams, mode); mode as rig.plant.payload_mode
PAYLOADS = ((0.0, "hanging"), (50.0, "hanging"), (50.0, "pulley"))
#: per-axis tracker noise of the replica's measured tip (mm): half the simulated tracker's
#: 0.25 mm, standing in for the Kalman filter's smoothing
NOISE_MM = 0.125


@dataclass(frozen=True)
class ReplicaResult:
    """RMVDPE (%) of every loop of one replica run, and the learner's verdicts."""

    trajectory: str
    payload_g: float
    released_target: str
    seed: int
    rmvdpe_pct: list[float]
    accepted: list[bool]  # one per update (learning loops only)
    payload_mode: str = "hanging"
    switch_loop: int | None = None  # 1-based loop after which the model was frozen
    update_ms: list[float] = field(default_factory=list)
    final_weights: np.ndarray | None = None  # the trainer's weights at the end (float32)
    #: RMVDPE (%) of every loop on the plant's true tip (no noise): with a calibration, what
    #: the measured figure (``rmvdpe_pct``, the controller's view) misses
    true_rmvdpe_pct: list[float] = field(default_factory=list)

    @property
    def application_pct(self) -> float | None:
        """Mean RMVDPE of the loops run with the frozen model (None: it never froze)."""
        if self.switch_loop is None or self.switch_loop >= len(self.rmvdpe_pct):
            return None
        return float(np.mean(self.rmvdpe_pct[self.switch_loop:]))


def proposed_rig(rig: RigConfig) -> RigConfig:
    """``rig`` with the learning settings of :data:`PROPOSED_LEARNING`."""
    return rig.replace(learning=replace(rig.learning, **PROPOSED_LEARNING))


def run_replica(rig: RigConfig, trajectory: str = "circle", loops: int = 15, seed: int = 0,
                released_target: str | None = None, noise_mm: float = NOISE_MM,
                freeze_below_pct: float | None = None, *,
                start_weights: np.ndarray | None = None, replay_pools: int = 0,
                refine: Callable[[Trainer, np.ndarray, np.ndarray], None] | None = None,
                noise_seed: int | None = None, calibration: CalibrationResult | None = None,
                **spec_overrides: object) -> ReplicaResult:
    """Learn online for ``loops`` loops of ``trajectory`` on a fresh plant of ``rig``.

    ``released_target`` overrides ``rig.learning.released_target``; everything else (FTRL,
    epochs, batch, limits) is the rig's, then ``spec_overrides`` (TrainerSpec fields).
    ``freeze_below_pct``: stop learning after the first loop below it (RMVDPE %).
    ``start_weights``: begin from these (e.g. a free-space result's ``final_weights``) instead
    of the one-epoch CC pretraining; ``replay_pools``: each update also trains on this many
    previous pools (the batch grows to hold them all); ``refine(trainer, tips, lengths)``: runs
    after each update (an experiment's extra step); ``noise_seed``: the tracker noise's seed
    (default ``seed``). Lengths mm, tips in frame B (the plant's).
    ``calibration``: measure as the controller would (see the module doc: its zero, encoder
    counts, the tip through its registration); None: with the simulator's truth.
    """
    if loops < 1:
        raise ValueError(f"loops = {loops} must be >= 1")
    if replay_pools < 0:
        raise ValueError(f"replay_pools = {replay_pools} must be >= 0")
    s = rig.robot.length_mm
    if start_weights is None:
        model, _ = pretrain_de_novo(rig, seed)  # what tdcr run starts from
        start_weights = model.get_flat()
    over = dict(spec_overrides)
    if released_target is not None:
        over["released_target"] = released_target
    traj = make_trajectory(trajectory)
    if replay_pools:
        over.setdefault("batch_size", traj.n_points * (replay_pools + 1))
    spec = TrainerSpec.from_rig(rig, seed=seed, **over)
    trainer = Trainer(spec, np.asarray(start_weights, dtype=np.float32))
    plant = Plant(rig)
    measure = _measurement(rig, plant, calibration)
    zero = plant.zero_mm if calibration is None else calibration.zero_mm
    rng = np.random.default_rng(seed if noise_seed is None else noise_seed)
    pts = torch.tensor(traj.points, dtype=torch.float32)
    lo, hi = rig.safety.tendon_min_mm, rig.safety.tendon_max_mm
    n = traj.n_points
    tips = np.empty((n, 3))
    true_tips = np.empty((n, 3))
    lengths = np.empty((n, 4))
    errs: list[float] = []
    true_errs: list[float] = []
    accepted: list[bool] = []
    update_ms: list[float] = []
    history: list[tuple[np.ndarray, np.ndarray]] = []  # the pools replayed
    switch: int | None = None
    for j in range(loops):
        with torch.no_grad():
            cmd = trainer.model(pts).numpy().astype(np.float64)
        q = zero + np.clip(s - cmd, lo, hi)  # p = s - l, + = pulled in
        for k in range(n):
            st = plant.move_to(q[k])
            tip, modules = measure(st)
            tips[k] = tip + rng.normal(0.0, noise_mm, 3)
            true_tips[k] = st.tip_mm
            lengths[k] = s - (modules - zero)
        errs.append(float(np.linalg.norm(tips[:, :2] - traj.points, axis=1).mean() / s * 100))
        true_errs.append(float(np.linalg.norm(true_tips[:, :2] - traj.points, axis=1).mean()
                               / s * 100))
        if switch is not None:
            continue
        history = [*history[-replay_pools:], (tips[:, :2].copy(), lengths.copy())] \
            if replay_pools else [(tips[:, :2], lengths)]
        pool_tips = np.concatenate([h[0] for h in history])
        pool_lengths = np.concatenate([h[1] for h in history])
        res = trainer.update(pool_tips, pool_lengths)
        accepted.append(res.accepted)
        update_ms.append(res.elapsed_ms)
        if refine is not None:
            refine(trainer, pool_tips, pool_lengths)
        if freeze_below_pct is not None and errs[-1] < freeze_below_pct:
            switch = j + 1
    return ReplicaResult(trajectory, float(rig.plant.payload_g), spec.released_target, seed,
                         errs, accepted, str(rig.plant.payload_mode), switch, update_ms,
                         trainer.weights, true_errs)


def _measurement(rig: RigConfig, plant: Plant, calibration: CalibrationResult | None
                 ) -> Callable[[object], tuple[np.ndarray, np.ndarray]]:
    """``measure(state)`` -> (tip in B (3,) mm, module positions (4,) mm) after a
    ``plant.move_to``: the truth without ``calibration``, else what the controller would see
    (the marker's pose in T made by the simulated tracker's geometry, noise-free here, through
    the calibration's registration; the encoders' counts)."""
    if calibration is None:
        return lambda st: (st.tip_mm, plant.module_mm)  # type: ignore[attr-defined]
    tr = rig.plant.tracker  # the simulator's side: how the marker's pose comes about
    R_TB = Rotation.from_rotvec(np.asarray(tr.base_in_tracker_rotvec, float)).as_matrix()
    t_TB = np.asarray(tr.base_in_tracker_mm, float)
    offset = np.asarray(tr.marker_offset_mm, float)
    reg = calibration.registration  # the controller's side
    cpm = rig.drives.counts_per_mm

    def measure(st: object) -> tuple[np.ndarray, np.ndarray]:
        tip_R = st.tip_R  # type: ignore[attr-defined]
        p_T = R_TB @ (st.tip_mm + tip_R @ offset) + t_TB  # type: ignore[attr-defined]
        q_T = Rotation.from_matrix(R_TB @ tip_R).as_quat(scalar_first=True, canonical=True)
        return reg.tip_in_base(p_T, q_T), np.rint(plant.module_mm * cpm) / cpm

    return measure


def loops_to(rmvdpe_pct: Sequence[float], threshold_pct: float = 1.0) -> int | None:
    """1-based index of the first loop below ``threshold_pct``, None if none is."""
    for i, r in enumerate(rmvdpe_pct):
        if r < threshold_pct:
            return i + 1
    return None


def _fmt(v: float | None, scale: float = 1.0) -> str:
    return "-" if v is None else f"{v * scale:.2f}"


def _case_row(r: ReplicaResult, learning: str, s_mm: float) -> str:
    ref = PAPER_TABLE2[r.trajectory]
    at = r.rmvdpe_pct[r.switch_loop - 1] if r.switch_loop else None
    app = r.application_pct
    return (f"{r.trajectory:10} {r.payload_g:4.0f}g {r.payload_mode:>7} {learning:>8} {r.seed:4d} "
            f"{r.rmvdpe_pct[0]:6.2f} {r.switch_loop or '-':>6} "
            f"{_fmt(at):>6} {_fmt(app):>6} {_fmt(app, s_mm / 100.0):>6} "
            f"{np.median(r.update_ms):6.0f}  {ref['FRMVDPE']:5.2f}/{ref['LRMVDPE']:4.2f}  "
            + " ".join(f"{v:.2f}" for v in r.rmvdpe_pct))


def proposed_vs_before(results: Sequence[tuple[str, ReplicaResult]]) -> list[dict[str, object]]:
    """The proposed update beside the update as it was, case by case (same trajectory, payload
    and seed): last loop's RMVDPE (%) of both and their ratio, switch loops, application RMVDPE;
    only cases run with both settings."""
    before = {(r.trajectory, r.payload_g, r.payload_mode, r.seed): r
              for name, r in results if name == "before"}
    rows: list[dict[str, object]] = []
    for name, r in results:
        b = before.get((r.trajectory, r.payload_g, r.payload_mode, r.seed))
        if name != "proposed" or b is None:
            continue
        rows.append({"trajectory": r.trajectory, "payload_g": r.payload_g,
                     "payload_mode": r.payload_mode, "seed": r.seed,
                     "last_loop": len(r.rmvdpe_pct),
                     "before_last_pct": b.rmvdpe_pct[-1], "proposed_last_pct": r.rmvdpe_pct[-1],
                     "last_ratio": r.rmvdpe_pct[-1] / b.rmvdpe_pct[-1],
                     "before_switch_loop": b.switch_loop, "proposed_switch_loop": r.switch_loop,
                     "before_application_pct": b.application_pct,
                     "proposed_application_pct": r.application_pct})
    return rows


def _print_comparison(rows: Sequence[dict[str, object]], refine: int | None) -> None:
    how = "the rig file's" if refine is None else str(refine)
    print(f"proposed vs before (same case and seed; proposed with {how} L-BFGS iterations); "
          f"reference: last loop proposed / before <= {LAST_LOOP_RATIO_REFERENCE:g} (circle, "
          "free, seed 0, 6 loops, FTRL alone, where it was first measured)")
    print(f"{'trajectory':10} {'load':>5} {'mode':>7} {'seed':>4} {'loop':>4} {'before':>7} "
          f"{'propsd':>7} {'ratio':>6} {'ref':>5} {'switch b/p':>10} {'app b/p':>11}")
    for c in rows:
        switch = "/".join("-" if v is None else str(v)
                          for v in (c["before_switch_loop"], c["proposed_switch_loop"]))
        app = "/".join(_fmt(v) for v in (c["before_application_pct"],  # type: ignore[arg-type]
                                         c["proposed_application_pct"]))
        print(f"{c['trajectory']:10} {c['payload_g']:4.0f}g {c['payload_mode']:>7} "
              f"{c['seed']:4d} {c['last_loop']:4d} {c['before_last_pct']:7.3f} "
              f"{c['proposed_last_pct']:7.3f} {c['last_ratio']:6.3f} "
              f"{LAST_LOOP_RATIO_REFERENCE:5.2f} {switch:>10} {app:>11}")


def calibrate_on_sim(rig_path: str | Path | None = None,
                     say: Callable[[str], None] = print) -> CalibrationResult:
    """Zero and register ``rig_path`` (the shipped rig by default) on ``tdcr sim`` in lockstep,
    as ``tdcr calibrate`` does: what the replica then measures with (no truth)."""
    from calibration.registration import Registration
    from calibration.zeroing import ZeroingResult
    from controller.rig_config import default_rig_path
    from tdcr.sim_check import run_on_sim

    path = Path(rig_path) if rig_path is not None else default_rig_path()
    res = run_on_sim(path)
    cal = CalibrationResult.of(load_rig(path), ZeroingResult.from_dict(res["zeroing"]),
                               Registration.from_dict(res["registration"]))
    say(f"calibrated on tdcr sim (lockstep, {res['wall_s']:.0f} s): registration residual "
        f"{cal.registration.residual_rms_mm:.3f} mm; measuring as the controller does")
    return cal


def main(argv: Sequence[str] | None = None) -> int:
    """Run the cases, print a table beside the paper's Table 2, write JSON."""
    ap = argparse.ArgumentParser(prog="python -m benchmarks.online_replica", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, required=True, help="results file to write")
    ap.add_argument("--loops", type=int, default=8)
    ap.add_argument("--seeds", type=int, default=1, help="seeds 0..N-1 per case")
    ap.add_argument("--quick", action="store_true", help="circle only, no payload")
    ap.add_argument("--learning", choices=("before", "rig", "proposed", "both"), default="both",
                    help="before: the rig file's learning values with BEFORE_SPEC; rig: the rig "
                         "file's values with TrainerSpec's defaults; proposed: "
                         "PROPOSED_LEARNING; both: before and proposed")
    ap.add_argument("--refine-iterations", type=int, default=None,
                    help="L-BFGS iterations after the FTRL steps of the rig and proposed "
                         "settings (default: the rig file's; 0: FTRL alone, as the reference "
                         "ratio was measured; before: always 0)")
    ap.add_argument("--calibration", type=Path, default=None,
                    help="measure as the controller would, with this calibration's zero and "
                         "registration (default: calibrate on tdcr sim first)")
    ap.add_argument("--truth", action="store_true",
                    help="measure with the simulator's truth (true zero and tip): comparison "
                         "only, never for tuning")
    ap.add_argument("--freeze-below", type=float, default=None,
                    help="freeze after the first loop below this RMVDPE %% (default: the "
                         "monitor's threshold - band)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    base = load_rig()
    if args.truth and args.calibration is not None:
        ap.error("give --calibration PATH or --truth, not both")
    if args.truth:
        cal = None
    elif args.calibration is not None:
        cal = CalibrationResult.load(args.calibration, base)
    else:
        cal = calibrate_on_sim()
    freeze = args.freeze_below if args.freeze_below is not None else \
        base.learning.threshold_pct - base.learning.band_pct
    trajs = ("circle",) if args.quick else ("circle", "rectangle", "triangle")
    payloads = PAYLOADS[:1] if args.quick else PAYLOADS
    settings = ("before", "proposed") if args.learning == "both" else (args.learning,)
    refine = {} if args.refine_iterations is None else \
        {"refine_iterations": args.refine_iterations}
    results: list[tuple[str, ReplicaResult]] = []
    print(f"RMVDPE %; model frozen after the first loop below {freeze:g} % (the switch); "
          "app = mean of the frozen loops; app mm = MVDPE")
    print(f"{'trajectory':10} {'load':>5} {'mode':>7} {'learning':>8} {'seed':>4} {'first':>6} "
          f"{'switch':>6} {'at sw':>6} {'app':>6} {'app mm':>6} {'upd ms':>6}  paper F/L  "
          "per loop")
    for traj in trajs:
        for pay, mode in payloads:
            rig0 = base.replace(plant=replace(base.plant, payload_g=pay, payload_mode=mode))
            for name in settings:
                rig = proposed_rig(rig0) if name == "proposed" else rig0
                for seed in range(args.seeds):
                    over = BEFORE_SPEC if name == "before" else refine
                    r = run_replica(rig, traj, args.loops, seed=seed, freeze_below_pct=freeze,
                                    calibration=cal, **over)
                    results.append((name, r))
                    print(_case_row(r, name, base.robot.length_mm), flush=True)
    summary: dict[str, dict[str, float | None]] = {}
    for name in settings:
        for pay, mode in payloads:
            rs = [r for n, r in results if n == name and r.payload_g == pay
                  and r.payload_mode == mode]
            apps = [r.application_pct for r in rs]
            key = f"{name}/{pay:g}g/{mode}"
            summary[key] = {
                "runs": float(len(rs)),
                "switched": float(sum(a is not None for a in apps)),
                "mean_application_pct": (float(np.mean([a for a in apps if a is not None]))
                                         if any(a is not None for a in apps) else None),
                "worst_switch_loop": (float(max(r.switch_loop for r in rs if r.switch_loop))
                                      if any(r.switch_loop for r in rs) else None),
            }
            sm = summary[key]
            app = sm["mean_application_pct"]
            print(f"{key:28} switched {sm['switched']:.0f}/{sm['runs']:.0f}, latest switch loop "
                  f"{sm['worst_switch_loop']}, mean application RMVDPE {_fmt(app)} % = "
                  f"{_fmt(app, base.robot.length_mm / 100.0)} mm (goal <= 0.5 % = 1.0 mm, "
                  "switch <= 5)")
    comparison = proposed_vs_before(results)
    if comparison:
        _print_comparison(comparison, args.refine_iterations)
    out = {
        "benchmark": "online_replica",
        "loops": args.loops,
        "noise_mm": NOISE_MM,
        "measured_with": "truth" if cal is None else str(args.calibration or "calibrated on "
                                                              "tdcr sim"),
        "freeze_below_pct": freeze,
        "learning": {k: getattr(base.learning, k) for k in
                     ("ftrl_alpha", "ftrl_beta", "ftrl_initial_accum", "ftrl_max_accum",
                      "epochs_per_update", "batch_size", "released_target")},
        "proposed_learning": PROPOSED_LEARNING,
        "before_spec": BEFORE_SPEC,
        "paper_table2": PAPER_TABLE2,
        "summary": summary,
        "last_loop_ratio_reference": LAST_LOOP_RATIO_REFERENCE,
        "refine_iterations": args.refine_iterations,
        "proposed_vs_before": comparison,
        "cases": [{"learning": name, "trajectory": r.trajectory, "payload_g": r.payload_g,
                   "payload_mode": r.payload_mode, "released_target": r.released_target,
                   "seed": r.seed, "rmvdpe_pct": r.rmvdpe_pct,
                   "true_rmvdpe_pct": r.true_rmvdpe_pct, "accepted": r.accepted,
                   "switch_loop": r.switch_loop,
                   "rmvdpe_at_switch_pct": (r.rmvdpe_pct[r.switch_loop - 1]
                                            if r.switch_loop else None),
                   "application_pct": r.application_pct,
                   "update_ms_median": float(np.median(r.update_ms)),
                   "loops_to_1pct": loops_to(r.rmvdpe_pct)} for name, r in results],
    }
    write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
