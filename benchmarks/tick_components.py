"""Per-tick cost of the loop's in-process components (tip filter, safety, pool, monitor, log).

    python -m benchmarks.tick_components [--json PATH] [--calls 20000]

Per call, single thread, microseconds (median and p99): ``tip_filter`` (one fuse of a new frame
+ predict to now, the filter's scalar maths) beside ``filterpy_kf`` (filterpy's KalmanFilter on
the same 6-state model: predict + update + a predicted copy to now), ``registration``
(tracker_to_base), ``safety_apply``, ``pool_push_record`` (encoder push + one aligned record),
``monitor_add_point``, ``run_log_put``; and, once per 100-point loop (allocates),
``monitor_end_loop_us`` (desired z solved per point) and ``monitor_end_loop_z_given_us``.
The VM stalls now and then, so p99 moves between runs: compare within one run.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.report import atomic_write_json, machine_info, parser, per_call_us, print_rows


def _stats(us: np.ndarray) -> dict[str, float]:
    return {"us_median": float(np.median(us)), "us_p99": float(np.percentile(us, 99))}


def measure(calls: int) -> dict[str, Any]:
    """Every figure of the benchmark."""
    from filterpy.kalman import KalmanFilter

    from controller.learning.cache_pool import CachePool
    from controller.learning.monitor import QualityMonitor
    from controller.loop.safety import SafetyFilter
    from controller.loop.tip_filter import Registration, TipFilter
    from controller.modes import Mode
    from controller.records.run_log import RunLog, TickRecord
    from controller.rig_config import load_rig

    rig = load_rig()
    rng = np.random.default_rng(0)
    res: dict[str, Any] = {}

    # tip filter: a new frame every call (the worst case; 3 of 4 ticks only predict)
    f = TipFilter.from_rig(rig)
    zs = rng.normal(0.0, 0.25, (calls + 1, 3)) + np.array([30.0, 20.0, 190.0])
    k = [0]

    def tip() -> None:
        i = k[0] = k[0] + 1
        f.fuse(1000 + i, zs[i], i / 60.0 + 0.017)
        f.predict(i / 60.0 + 0.02)

    res["tip_filter"] = _stats(per_call_us(tip, calls))

    kf = KalmanFilter(dim_x=6, dim_z=3)
    dt = 1.0 / 60.0
    F = np.eye(6)
    F[:3, 3:] = np.eye(3) * dt
    kf.F = F
    q = rig.loop.process_accel_mm_s2
    kf.Q = np.kron(q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]), np.eye(3))
    kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
    kf.R = np.eye(3) * rig.loop.measurement_noise_mm**2
    kf.x = np.concatenate([zs[0], np.zeros(3)])
    F_now = np.eye(6)
    F_now[:3, 3:] = np.eye(3) * 0.003
    j = [0]

    def fp() -> None:
        i = j[0] = j[0] + 1
        kf.predict()
        kf.update(zs[i])
        _ = F_now @ kf.x  # the estimate at now

    res["filterpy_kf"] = _stats(per_call_us(fp, calls))

    reg = Registration.identity((0.0, 0.0, 10.0))
    p_T, q_T, out3 = np.array([10.0, 0.0, 200.0]), np.array([1.0, 0.0, 0.0, 0.0]), np.empty(3)
    res["registration"] = _stats(per_call_us(lambda: reg.tracker_to_base(p_T, q_T, out3),
                                             calls))

    sf = SafetyFilter(rig)
    cmds = rng.normal(0.0, 0.05, (calls + 1, 4))
    m = [0]

    def safety() -> None:
        i = m[0] = m[0] + 1
        sf.check_desired(30.0, 40.0)
        sf.apply(cmds[i])

    res["safety_apply"] = _stats(per_call_us(safety, calls))

    pool = CachePool(calls + 10, rig.robot.length_mm)
    p4 = np.array([1.0, -1.0, 0.5, -0.5])
    tip3 = np.array([3.0, 4.0, 198.0])
    n = [0]

    def pool_tick() -> None:
        i = n[0] = n[0] + 1
        t = i * 0.004
        pool.push_positions(t, p4)
        pool.record(t - 0.0191, tip3, Mode.LEARNING)

    res["pool_push_record"] = _stats(per_call_us(pool_tick, calls))

    mon = QualityMonitor.from_rig(rig, 100)

    def mon_tick() -> None:
        if mon.loop_complete:
            mon.discard_loop()
        mon.add_point(30.0, 40.0, tip3)

    res["monitor_add_point"] = _stats(per_call_us(mon_tick, calls))
    for key, z_d in (("monitor_end_loop_us", float("nan")),
                     ("monitor_end_loop_z_given_us", 190.0)):
        mon.discard_loop()
        ends = []
        for _ in range(50):
            for _ in range(100):
                mon.add_point(30.0, 40.0, tip3 + rng.normal(0.0, 1.0, 3), z_d)
            t0 = time.perf_counter()
            mon.end_loop()
            ends.append((time.perf_counter() - t0) * 1e6)
        res[key] = float(np.median(ends))

    with tempfile.TemporaryDirectory() as d:
        log = RunLog(Path(d) / "bench.csv", capacity=calls + 10)
        rec = TickRecord()
        res["run_log_put"] = _stats(per_call_us(lambda: log.put(rec), calls))
        log.close()
        res["run_log_dropped"] = log.dropped
    return res


def main(argv: list[str] | None = None) -> int:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--calls", type=int, default=20000)
    args = p.parse_args(argv)
    res = measure(args.calls)
    rows = []
    for key in ("tip_filter", "filterpy_kf", "registration", "safety_apply",
                "pool_push_record", "monitor_add_point", "run_log_put"):
        ref = ("design.md: filterpy ~17 us" if key == "filterpy_kf"
               else f"filterpy here: {res['filterpy_kf']['us_median']:.1f} us"
               if key == "tip_filter" else "tick budget 500 us")
        ok = (res[key]["us_median"] < res["filterpy_kf"]["us_median"]) if key == "tip_filter" \
            else res[key]["us_p99"] < 500
        rows.append((f"{key} median / p99 (us)",
                     f"{res[key]['us_median']:.2f} / {res[key]['us_p99']:.2f}", ref,
                     "yes" if ok else "no"))
    rows.append(("monitor_end_loop (us, once per loop)", f"{res['monitor_end_loop_us']:.0f}",
                 "once per 100 points", ""))
    rows.append(("monitor_end_loop, desired z given (us)",
                 f"{res['monitor_end_loop_z_given_us']:.0f}", "once per 100 points", ""))
    print_rows("per-tick components", rows)
    if args.json:
        atomic_write_json(args.json, {"machine": machine_info(), "calls": args.calls, **res})
    return 0


if __name__ == "__main__":
    sys.exit(main())
