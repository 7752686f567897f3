"""Batch-1 latency of the inverse model as the loop calls it, and of a hot weight swap.

    python -m benchmarks.inference [--json PATH] [--calls 20000] [--weights FILE]

Per call, single thread, under ``torch.no_grad()``: the exported TorchScript CCMINN
(``torchscript_us_median``, ``torchscript_us_p99``), the eager module (``eager_us_median``), the
same network in plain numpy (``numpy_us_median``), and ``hotswap_us_median`` (``_p99``): adopting
a new weight vector with ``FlatSwapper.adopt`` (one copy into the live buffer). Also the FNN
baseline's figures under ``fnn``, and ``torchscript_inference_mode_us_median`` (the same call
under ``torch.inference_mode()``). The VM's speed varies (other load, host contention) by up
to 2x and it stalls now and then, so p99 moves between runs: compare figures of one run, and
``reference_tanh_us_median`` (one tiny torch op) tells how fast the machine was.
"""

from __future__ import annotations

import sys
import time
from typing import Any

import numpy as np

from benchmarks.report import atomic_write_json, machine_info, parser, per_call_us, print_rows

GOALS_US = {"torchscript_us_p99": 50.0, "hotswap_us_median": 10.0}


def measure(name: str, calls: int, weights: str | None) -> dict[str, Any]:
    """All figures for one architecture (``ccminn`` or ``fnn``)."""
    import torch

    from controller.models import CCMINNNumpy, FlatSwapper, FNNNumpy, make_inverse_model
    from controller.models.flat import script_and_warm
    from controller.rig_config import load_rig
    from controller.weights import load_weights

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

    with torch.no_grad():
        ts = per_call_us(lambda: scripted(tip), calls)
        ea = per_call_us(lambda: eager(tip), calls // 4)
    with torch.inference_mode():
        tsi = per_call_us(lambda: scripted(tip), calls)
    nump = per_call_us(lambda: twin(tip_np), calls)
    hs = per_call_us(swap, calls)
    return {
        "torchscript_us_median": float(np.median(ts)),
        "torchscript_us_p99": float(np.percentile(ts, 99)),
        "torchscript_inference_mode_us_median": float(np.median(tsi)),
        "eager_us_median": float(np.median(ea)),
        "numpy_us_median": float(np.median(nump)),
        "hotswap_us_median": float(np.median(hs)),
        "hotswap_us_p99": float(np.percentile(hs, 99)),
        "script_and_warmup_ms": warm_ms,
        "n_params": int(eager.n_params),
    }


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; see the module docstring."""
    import torch

    torch.set_num_threads(1)
    p = parser(__doc__.split("\n")[0])
    p.add_argument("--calls", type=int, default=20000)
    p.add_argument("--weights", default=None, help="a CCMINN weights file (default: seed 0)")
    args = p.parse_args(argv)
    if args.calls < 100:
        p.error("--calls must be >= 100")
    out: dict[str, Any] = {"machine": machine_info(), "calls": args.calls,
                           "torch": torch.__version__}
    ref_x = torch.rand(1, 20)
    out["reference_tanh_us_median"] = float(np.median(per_call_us(lambda: torch.tanh(ref_x),
                                                                  args.calls)))
    out.update(measure("ccminn", args.calls, args.weights))
    out["fnn"] = measure("fnn", args.calls, None)
    out["goals_us"] = GOALS_US
    rows = []
    for key in ("torchscript_us_median", "torchscript_us_p99",
                "torchscript_inference_mode_us_median", "eager_us_median", "numpy_us_median",
                "hotswap_us_median", "hotswap_us_p99", "script_and_warmup_ms"):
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
    print_rows("Inverse model, batch-1 latency (us)", rows)
    if args.json:
        atomic_write_json(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
