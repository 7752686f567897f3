"""Cost of online learning and of adopting weights: FTRL update, weight swap, shared memory.

    python -m benchmarks.learner [--json PATH] [--updates 15] [--reads 20000]

* ``learner_update_ms_median`` (``_p90``, ``_cpu_ms_median``): one FTRL update of a 100-pair pool
  as the learner runs it (epochs_per_update x pool / batch_size steps of MAPE + backward + FTRL,
  then validation), torch with one thread, in this process; wall and CPU time. Goal (issue 5):
  under 200 ms. ``proposed_*``: the same with ``benchmarks.online_replica.PROPOSED_LEARNING``
  (full-batch updates of 500 steps in ``controller.learning.ccminn_fit``'s compiled loop).
* ``submit_us_median``: ``LearnerHandle.submit`` of a 100-pair pool (copy into the staging
  array, crc32, seqlocked copy into the inbox), the loop's cost of feeding the learner.
* ``swap_us_median`` (``_p99``): ``LearnerHandle.poll_new_weights`` when a new version is there
  (seqlock read into staging, crc32, copy into the live scripted CCMINN's flat buffer, copy kept
  as last good); ``poll_idle_us_median``: the same call when nothing is new (the per-tick cost).
* ``adopt_us_*``, ``publish_us_median``, ``crc32_us_median``: the bare shared-vector read and
  write of a CCMINN-sized vector; ``contended_*``: shares of reads refused as busy / torn while a
  writer in another process publishes continuously.

The synthetic plant (:func:`distorted_cc_pool`) is the constant-curvature model with a
systematic distortion (tendon-displacement gain and per-tendon slack), the kind of error that
online learning has to remove from a CC-pretrained network.
"""

from __future__ import annotations

import sys
import time
from typing import Any

import numpy as np

from benchmarks.report import atomic_write_json, machine_info, parser, print_rows

GOALS = {"learner_update_ms_median": 200.0, "proposed_learner_update_ms_median": 200.0}
#: FTRL alpha used here and in the tests. With MAPE in percent as the loss, the rig's 0.05
#: stalls near 0.5 % pool MAPE on the synthetic plant; 3e-3 learns fastest over ten pools, 1e-3
#: more slowly but accepts every update (what the tests rely on)
ALPHA = 1e-3
GAIN = 1.25  # tendon displacement of the synthetic plant relative to the CC model
SLACK_MM = (0.6, -0.4, 0.3, -0.5)  # extra cable length per tendon of the synthetic plant


def distorted_cc_pool(n: int = 100, diameter_mm: float = 120.0, s_mm: float = 200.0,
                      D_mm: float = 8.0, gain: float = GAIN,
                      slack_mm: tuple[float, ...] = SLACK_MM, phase: float = 0.0
                      ) -> tuple[np.ndarray, np.ndarray]:
    """A pool on a circle (frame B, centred on the axis): tips (n, 2) mm, cable lengths (n, 4) mm
    of the synthetic plant l = s + gain * (l_cc - s) + slack, l_cc from eq. (1) with exact z."""
    from controller.kinematics import angles_from_tip, cable_lengths_from_angles

    a = phase + 2 * np.pi * np.arange(n) / n
    tips = 0.5 * diameter_mm * np.stack([np.cos(a), np.sin(a)], axis=1)
    theta, phi = angles_from_tip(tips[:, 0], tips[:, 1], s_mm, exact=True)
    l_cc = cable_lengths_from_angles(theta, phi, s_mm, D_mm)
    lengths = s_mm + gain * (l_cc - s_mm) + np.asarray(slack_mm)
    return tips.astype(np.float32), lengths.astype(np.float32)


def pretrained_weights(rig: Any = None, seed: int = 0) -> np.ndarray:
    """CCMINN after the paper's pretraining (sec. 3.1.1: one epoch on 100 constant-curvature
    pairs, ``calibration.train.pretrain_cc``): the start of online learning."""
    import torch

    from calibration.train import pretrain_cc
    from controller.model_names import DEFAULT_INVERSE_MODEL
    from controller.models import make_inverse_model
    from controller.rig_config import load_rig

    rig = rig or load_rig()
    torch.manual_seed(seed)
    m = make_inverse_model(DEFAULT_INVERSE_MODEL, rig.robot.length_mm,
                           rig.robot.tendon_radius_mm, seed=seed)
    pretrain_cc(m, rig)
    return m.get_flat()


def learner_update_ms(n_pairs: int = 100, updates: int = 15, rig: Any = None,
                      alpha: float = ALPHA) -> dict[str, float]:
    """Median and p90 wall time (ms) of one learner update of an ``n_pairs`` pool, one torch
    thread (the learner's setting; restored afterwards), from the pretrained CCMINN; also the
    pool MAPE (%) before the first and after the last update and the accepted share."""
    import torch

    from controller.learning.ftrl import FtrlParams
    from controller.learning.online_training import Trainer, TrainerSpec
    from controller.rig_config import load_rig

    rig = rig or load_rig()
    spec = TrainerSpec.from_rig(rig, ftrl=FtrlParams.from_config(rig.learning, alpha=alpha))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        trainer = Trainer(spec, pretrained_weights(rig))
        times = []
        cpu = []
        accepted = 0
        first = last = None
        for k in range(updates + 1):
            tips, lengths = distorted_cc_pool(n_pairs, s_mm=spec.s_mm, D_mm=spec.D_mm,
                                              phase=0.01 * k)
            c0 = time.process_time()
            res = trainer.update(tips, lengths)
            c1 = time.process_time()
            accepted += res.accepted
            if k == 0:
                first = res.loss_before
                continue  # the first call pays for lazy initialisation
            times.append(res.elapsed_ms)
            cpu.append((c1 - c0) * 1e3)
            last = res.loss_after
    finally:
        torch.set_num_threads(threads)
    return {"learner_update_ms_median": float(np.median(times)),
            "learner_update_ms_p90": float(np.percentile(times, 90)),
            # CPU time of this process: what the update costs when other work shares the cores
            "learner_update_cpu_ms_median": float(np.median(cpu)),
            "pool_mape_initial_pct": float(first), "pool_mape_final_pct": float(last),
            "accepted_share": accepted / (updates + 1), "ftrl_alpha": alpha,
            "n_pairs": float(n_pairs), "steps_per_update": float(res.steps)}


def swap_cost_us(reads: int = 20000) -> dict[str, float]:
    """``LearnerHandle.poll_new_weights`` into a warmed-up scripted CCMINN (no learner process:
    this process writes the versions into the handle's weights segment)."""
    import torch

    from controller.learning.learner import LearnerHandle
    from controller.learning.online_training import TrainerSpec
    from controller.learning.weight_share import SharedVector
    from controller.model_names import DEFAULT_INVERSE_MODEL
    from controller.models import make_inverse_model, script_and_warm
    from controller.rig_config import load_rig

    rig = load_rig()
    spec = TrainerSpec.from_rig(rig)
    w0 = pretrained_weights(rig)
    live = make_inverse_model(DEFAULT_INVERSE_MODEL, spec.s_mm, spec.D_mm)
    live.set_flat(w0)
    scripted = script_and_warm(live, torch.tensor([[40.0, -10.0]]))
    into = scripted.flat.numpy()  # the live buffer the loop's model reads
    handle = LearnerHandle(spec, w0)
    sv = SharedVector.attach(handle.weights_name)
    try:
        writer = sv.writer()
        vecs = [w0 * 1.001, w0 * 0.999]
        clock = time.perf_counter_ns
        t_new = np.empty(reads)
        t_idle = np.empty(reads)
        for i in range(reads):
            writer.publish(vecs[i & 1])
            t0 = clock()
            v = handle.poll_new_weights(into)
            t1 = clock()
            handle.poll_new_weights(into)
            t2 = clock()
            if v is None:  # pragma: no cover - single writer, single thread
                raise RuntimeError("a published version was not adopted")
            t_new[i] = t1 - t0
            t_idle[i] = t2 - t1
        adopted_ok = bool(np.array_equal(into, vecs[(reads - 1) & 1]))
        tips, lengths = distorted_cc_pool(100)
        t_sub = np.empty(min(reads, 5000))
        for i in range(t_sub.shape[0]):
            t0 = clock()
            handle.submit(tips, lengths)
            t_sub[i] = clock() - t0
    finally:
        sv.close()
        handle.close()
    return {"swap_us_median": float(np.median(t_new)) / 1e3,
            "swap_us_p99": float(np.percentile(t_new, 99)) / 1e3,
            "poll_idle_us_median": float(np.median(t_idle)) / 1e3,
            "submit_us_median": float(np.median(t_sub)) / 1e3,
            "swap_reaches_live_model": float(adopted_ok), "n_params": float(into.shape[0])}


def loop_benchmark_hooks(rig: Any = None) -> tuple[Any, Any, Any]:
    """(swap, learner_update, close) for ``benchmarks.loop``: ``swap()`` publishes a new weight
    vector and adopts it into a live scripted CCMINN through the learner's shared memory (what
    the loop does between two ticks); ``learner_update()`` is one FTRL update of a 100-pair
    pool from the pretrained CCMINN (one torch thread, as in the learner); ``close()`` frees."""
    import torch

    from controller.learning.learner import LearnerHandle
    from controller.learning.online_training import Trainer, TrainerSpec
    from controller.learning.weight_share import SharedVector
    from controller.model_names import DEFAULT_INVERSE_MODEL
    from controller.models import make_inverse_model, script_and_warm
    from controller.rig_config import load_rig

    rig = rig or load_rig()
    spec = TrainerSpec.from_rig(rig)
    w0 = pretrained_weights(rig)
    live = make_inverse_model(DEFAULT_INVERSE_MODEL, spec.s_mm, spec.D_mm)
    live.set_flat(w0)
    scripted = script_and_warm(live, torch.tensor([[40.0, -10.0]]))
    into = scripted.flat.numpy()
    handle = LearnerHandle(spec, w0)
    sv = SharedVector.attach(handle.weights_name)
    writer = sv.writer()
    vecs = [w0 * 1.001, w0 * 0.999]
    state = {"i": 0}

    def swap() -> None:
        state["i"] += 1
        writer.publish(vecs[state["i"] & 1])
        if handle.poll_new_weights(into) is None:  # pragma: no cover - one writer, one reader
            raise RuntimeError("a published weight version was not adopted")

    trainer = Trainer(spec, w0)
    tips, lengths = distorted_cc_pool(100, s_mm=spec.s_mm, D_mm=spec.D_mm)

    def learner_update() -> None:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            trainer.update(tips, lengths)
        finally:
            torch.set_num_threads(threads)

    def close() -> None:
        sv.close()
        handle.close()

    return swap, learner_update, close


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; see the module docstring."""
    from controller.learning.weight_share import adoption_cost_us

    p = parser(__doc__.split("\n")[0])
    p.add_argument("--updates", type=int, default=15)
    p.add_argument("--reads", type=int, default=20000)
    args = p.parse_args(argv)
    if args.updates < 3 or args.reads < 100:
        p.error("--updates must be >= 3 and --reads >= 100")
    out: dict[str, Any] = {"machine": machine_info()}
    out.update(learner_update_ms(updates=args.updates))
    # the learning settings of benchmarks.online_replica.PROPOSED_LEARNING (full-batch compiled
    # update, 500 steps), until they are the rig file's defaults
    from benchmarks.online_replica import proposed_rig
    from controller.rig_config import load_rig

    prop = learner_update_ms(updates=args.updates, rig=proposed_rig(load_rig()))
    out.update({f"proposed_{k}": v for k, v in prop.items()})
    out.update(swap_cost_us(args.reads))
    out.update(adoption_cost_us(reads=args.reads, contended=True))
    out["goals"] = GOALS
    rows = []
    for key, val in out.items():
        if not isinstance(val, float):
            continue
        goal = GOALS.get(key)
        rows.append((key, f"{val:.3f}", "" if goal is None else f"< {goal:g}",
                     "" if goal is None else ("yes" if val < goal else "NO")))
    print_rows("learner and weight hand-over", rows)
    if args.json:
        atomic_write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
