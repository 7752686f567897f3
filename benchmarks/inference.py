"""Batch-1 latency of the inverse model as the loop calls it, and of a hot weight swap.

    python -m benchmarks.inference [--json PATH] [--calls 20000] [--cold-calls 1000]
                                   [--weights FILE] [--priority 50] [--no-rt]

Per call, in one measuring thread run as the loop thread runs (SCHED_FIFO at ``--priority``
when permitted, ``realtime`` in the JSON says what was granted; ``--no-rt``: none), single
torch thread, with automatic garbage collection off (the loop keeps it out of its ticks,
``GcPause``): the exported TorchScript CCMINN as ``ControlLoop`` calls it, ``infer_one(x, y)``
(two floats in, four cable lengths out) under ``torch.inference_mode()``
(``torchscript_us_median``, ``torchscript_us_p99``, wall time); its tensor ``forward`` (1, 2) ->
(1, 4) under ``torch.no_grad()`` (``torchscript_forward_us_median`` / ``_p99``); the eager
module (``eager_us_median``), the same network in plain numpy (``numpy_us_median``), and
``hotswap_us_median`` (``_p99``): adopting a new weight vector with ``FlatSwapper.adopt`` (one
copy into the live buffer). Also the FNN baseline's figures under ``fnn``.

Work against waiting: ``torchscript_cpu_us_median`` / ``_p99`` are the same calls' thread CPU
time (time the thread was preempted is not in them). ``torchscript_cold_us_median`` / ``_p99``
(and ``_cold_cpu_``): calls that each follow a 4 ms sleep, as the 250 Hz loop calls the model
(caches cold; several times the back-to-back figure on this VM). The VM's speed varies (other
load, host contention) by up to 2x and it stalls now and then, so p99 moves between runs:
compare figures of one run; ``reference_tanh_us_median`` (one tiny torch op) tells how fast the
machine was, ``load_avg_before`` / ``_after`` how busy.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from benchmarks.cpu_timing import after_gap_us, no_gc, per_call_wall_cpu_us
from benchmarks.report import atomic_write_json, machine_info, parser, per_call_us, print_rows

GOALS_US = {"torchscript_us_p99": 50.0, "hotswap_us_median": 10.0}


def measure(name: str, calls: int, weights: str | None, cold_calls: int = 0) -> dict[str, Any]:
    """All figures for one architecture (``ccminn`` or ``fnn``)."""
    import torch

    from controller.models import CCMINNNumpy, FlatSwapper, FNNNumpy, make_inverse_model
    from controller.models.flat import script_and_warm
    from controller.models.weights import load_weights
    from controller.rig_config import load_rig

    rig = load_rig()
    s, D = rig.robot.length_mm, rig.robot.tendon_radius_mm
    eager = make_inverse_model(name, s, D, seed=0)
    if weights:
        load_weights(weights, eager)
    live = make_inverse_model(name, s, D, seed=0)
    live.set_flat(eager.get_flat())
    tip = torch.tensor([[42.0, -17.0]])
    t0 = time.perf_counter()
    scripted = script_and_warm(live, tip, warmup=50)
    warm_ms = (time.perf_counter() - t0) * 1e3
    flat = eager.get_flat()
    twin = CCMINNNumpy(flat, s, D) if name == "ccminn" else FNNNumpy(flat, s)
    tip_np = tip.numpy().astype(float)
    swapper = FlatSwapper(scripted)
    new = [live.get_flat(), (live.get_flat() * 1.001).astype(np.float32)]
    k = [0]

    def swap() -> None:
        k[0] ^= 1
        swapper.adopt(new[k[0]])

    infer = scripted.infer_one
    x, y = float(tip[0, 0]), float(tip[0, 1])
    with no_gc():
        with torch.inference_mode():  # as ControlLoop.run calls it
            ts, ts_cpu = per_call_wall_cpu_us(lambda: infer(x, y), calls)
            cold = after_gap_us(lambda: infer(x, y), cold_calls) if cold_calls else None
        with torch.no_grad():
            fwd = per_call_us(lambda: scripted(tip), calls)
            ea = per_call_us(lambda: eager(tip), calls // 4)
        nump = per_call_us(lambda: twin(tip_np), calls)
        hs = per_call_us(swap, calls)
    out: dict[str, Any] = {}
    if cold is not None:
        out = {"torchscript_cold_us_median": float(np.median(cold[0])),
               "torchscript_cold_us_p99": float(np.percentile(cold[0], 99)),
               "torchscript_cold_cpu_us_median": float(np.median(cold[1])),
               "torchscript_cold_cpu_us_p99": float(np.percentile(cold[1], 99))}
    return {
        "torchscript_us_median": float(np.median(ts)),
        "torchscript_us_p99": float(np.percentile(ts, 99)),
        "torchscript_cpu_us_median": float(np.median(ts_cpu)),
        "torchscript_cpu_us_p99": float(np.percentile(ts_cpu, 99)),
        **out,
        "torchscript_forward_us_median": float(np.median(fwd)),
        "torchscript_forward_us_p99": float(np.percentile(fwd, 99)),
        "eager_us_median": float(np.median(ea)),
        "numpy_us_median": float(np.median(nump)),
        "hotswap_us_median": float(np.median(hs)),
        "hotswap_us_p99": float(np.percentile(hs, 99)),
        "script_and_warmup_ms": warm_ms,
        "n_params": int(eager.n_params),
    }


def in_thread(fn: Callable[[], dict[str, Any]], priority: int) -> tuple[dict[str, Any],
                                                                        dict[str, Any] | None]:
    """Run ``fn`` in a new thread, at SCHED_FIFO ``priority`` when > 0 (and permitted).

    Returns its result and the real-time report (None without real-time measures).
    """
    import threading

    from controller.loop.realtime import realtime_setup

    box: dict[str, Any] = {}

    def body() -> None:
        try:
            if priority > 0:
                box["rt"] = realtime_setup(priority=priority, sched_fifo=True,
                                           lock_memory=False).as_dict()
            box["out"] = fn()
        except BaseException as exc:  # surfaced in the calling thread
            box["error"] = exc

    th = threading.Thread(target=body, name="inference-bench", daemon=True)
    th.start()
    th.join()
    if "error" in box:
        raise box["error"]
    return box["out"], box.get("rt")


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; see the module docstring."""
    import torch

    torch.set_num_threads(1)
    p = parser(__doc__.split("\n")[0])
    p.add_argument("--calls", type=int, default=20000)
    p.add_argument("--cold-calls", type=int, default=1000,
                   help="calls after a 4 ms sleep each (0: skip), CCMINN only")
    p.add_argument("--weights", default=None, help="a CCMINN weights file (default: seed 0)")
    p.add_argument("--priority", type=int, default=50,
                   help="SCHED_FIFO priority of the measuring thread (1..99)")
    p.add_argument("--no-rt", action="store_true", help="measure without real-time priority")
    args = p.parse_args(argv)
    if not 1 <= args.priority <= 99:
        p.error("--priority must be in 1..99")
    if args.calls < 100:
        p.error("--calls must be >= 100")
    if args.cold_calls < 0:
        p.error("--cold-calls must be >= 0")
    out: dict[str, Any] = {"machine": machine_info(), "calls": args.calls,
                           "cold_calls": args.cold_calls, "torch": torch.__version__,
                           "load_avg_before": list(os.getloadavg())}
    ref_x = torch.rand(1, 20)

    def run() -> dict[str, Any]:
        torch.set_num_threads(1)
        res: dict[str, Any] = {"reference_tanh_us_median": float(np.median(
            per_call_us(lambda: torch.tanh(ref_x), args.calls)))}
        res.update(measure("ccminn", args.calls, args.weights, args.cold_calls))
        res["fnn"] = measure("fnn", args.calls, None)
        return res

    res, rt = in_thread(run, 0 if args.no_rt else args.priority)
    out.update(res)
    out["realtime"] = rt
    out["load_avg_after"] = list(os.getloadavg())
    out["goals_us"] = GOALS_US
    rows = []
    keys = ["torchscript_us_median", "torchscript_us_p99", "torchscript_cpu_us_median",
            "torchscript_cpu_us_p99"]
    if args.cold_calls:
        keys += ["torchscript_cold_us_median", "torchscript_cold_us_p99"]
    for key in (*keys, "torchscript_forward_us_median", "eager_us_median",
                "numpy_us_median", "hotswap_us_median", "hotswap_us_p99",
                "script_and_warmup_ms"):
        goal = GOALS_US.get(key)
        ok = "" if goal is None else ("yes" if out[key] < goal else "NO")
        ref = f"< {goal:g}" if goal is not None else ""
        rows.append((f"ccminn {key}", f"{out[key]:.1f}", ref, ok))
    for key in ("torchscript_us_median", "torchscript_us_p99", "eager_us_median",
                "numpy_us_median"):
        rows.append((f"fnn {key}", f"{out['fnn'][key]:.1f}", "", ""))
    rows.append(("reference: one torch.tanh (1, 20)", f"{out['reference_tanh_us_median']:.2f}",
                 "~1.5 on a quiet VM of this kind", ""))
    rows.append(("design note, ~1k-param MLP", "", "numpy ~5, TorchScript ~11, eager ~26", ""))
    rows.append(("load average (1 min) before / after",
                 f"{out['load_avg_before'][0]:.2f} / {out['load_avg_after'][0]:.2f}",
                 "> 2 on 2 vCPUs: other load in every figure", ""))
    print_rows("Inverse model, batch-1 latency (us)", rows)
    if args.json:
        atomic_write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
