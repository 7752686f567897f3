"""The lab's first command in real time, measured: ``tdcr run --calibrate`` against a real-time
``tdcr sim`` (no lockstep), repeated, beside what this machine's scheduler allows at all.

``python -m benchmarks.realtime_run [--runs 3] [--loops 6] [--json PATH] [-- RUN OPTIONS]``
starts, for each run, a fresh real-time ``tdcr sim`` on 127.0.0.1 and ``tdcr run --calibrate
--trajectory circle --loops N`` against it (a folder of its own under a temporary directory,
or ``--out DIR``), and reports per run: exit status, stop reason, per-loop MVDPE and mode,
the true MVDPE beside it (the simulator's truth log, joined afterwards: the controller never
sees it), overruns, lateness p99 / max, tick compute p50 / p99, and the first overruns'
times. Options after ``--`` go to ``tdcr run`` (e.g. ``--set drives.tpdo_timeout_cycles=15``).

The reference is the machine's own floor: a SCHED_FIFO thread (priority 60 when permitted)
that sleeps to 1 ms deadlines for ``--floor-s`` seconds, alone, once as it is and once with the
CPUs' wake-up latency held at 0 us (``controller.loop.realtime.hold_cpu_wakeup_latency``, what the
controller and the simulator do in real time), and a thread that never sleeps (it reads the
clock in a loop at normal priority, as a SCHED_FIFO spinner would be throttled by the
kernel's real-time bandwidth limit: its gaps are the CPU taken away from it). Their delays
over 1 ms and over one control period (4 ms) say how many overruns the machine, not the
controller, makes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.report import atomic_write_json, machine_info, parser, print_rows
from controller.rig_config import load_rig
from simulator.sim_process import SimProcess
from simulator.truth_log import truth_figures

ROOT = Path(__file__).resolve().parents[1]
PERIOD_S = 0.004  # the shipped rig's control period (250 Hz)

_FLOOR = r"""
import json, os, sys, time
hold = sys.argv[2] == "1"
spin = sys.argv[4] == "1"
if hold:
    from controller.loop.realtime import hold_cpu_wakeup_latency
    held = hold_cpu_wakeup_latency() is None
else:
    held = False
fifo = False
if not spin:  # a FIFO spinner would meet the kernel's RT throttling (950 ms of every 1 s)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(60))
        fifo = True
    except (OSError, AttributeError):
        pass
seconds, period = float(sys.argv[1]), 1e-3
late = []
t_next = time.monotonic()
end = t_next + seconds
while spin:
    now = time.monotonic()
    late.append(now - t_next)  # the gap since the last reading
    t_next = now
    if now >= end:
        break
while not spin and t_next < end:
    t_next += period
    left = t_next - time.monotonic()
    if left > 0:
        time.sleep(left)
    now = time.monotonic()
    late.append(now - t_next)
    if now - t_next > period:
        t_next = now  # a late wake-up does not make a burst of catch-up wake-ups
print(json.dumps({"wakeups": len(late), "over_1ms": sum(x > 1e-3 for x in late),
                  "over_period": sum(x > float(sys.argv[3]) for x in late),
                  "max_ms": 1e3 * max(late), "sched_fifo": fifo, "latency_held": held}))
"""


def floor(seconds: float, hold: bool, spin: bool = False) -> dict[str, Any]:
    """The scheduler's floor: a lone SCHED_FIFO sleeper's late wake-ups, or (``spin``) a
    never-sleeping thread's gaps (see module doc)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", _FLOOR, str(seconds), "1" if hold else "0",
                          str(PERIOD_S), "1" if spin else "0"], capture_output=True, text=True,
                         env=env, check=True, timeout=seconds + 60).stdout
    return json.loads(out.strip().splitlines()[-1])


def one_run(out: Path, loops: int, extra: list[str]) -> dict[str, Any]:
    """One ``tdcr run --calibrate`` against a fresh real-time ``tdcr sim``."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    truth = out.parent / f"{out.name}.truth.csv"
    t0 = time.monotonic()
    with SimProcess("--truth-log", str(truth)) as sp:
        proc = subprocess.run(
            [sys.executable, "-m", "tdcr.cli", "run", "--calibrate", "--trajectory",
             "circle", "--loops", str(loops), "--bus", sp.bus, "--tracker-port", sp.pty,
             "--quiet", "--out", str(out), *extra],
            capture_output=True, text=True, env=env, cwd=out.parent, timeout=1800)
    res: dict[str, Any] = {"exit": proc.returncode, "wall_s": round(time.monotonic() - t0, 1)}
    summary_path = out / "summary.json"
    if not summary_path.exists():
        res["error"] = proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "?"
        return res
    s = json.loads(summary_path.read_text())
    if not (out / "run_log.csv").exists():  # it stopped before its loop ran
        res.update({"stop": s["stop"]["text"], "phase": s.get("phase"),
                    "error": s["stop"]["text"]})
        return res
    true = truth_figures(out, truth, load_rig())
    res.update({
        "stop": s["stop"]["text"],
        "loops": [{"loop": r["loop"], "mvdpe_mm": round(r["mvdpe_mm"], 3),
                   "true_mvdpe_mm": round(t["true_mvdpe_mm"], 3),
                   "true_max_vdpe_mm": round(t["true_max_vdpe_mm"], 3),
                   "mode": r["mode_after"]} for r, t in zip(s["loops"], true["loops"],
                                                           strict=True)],
        "truth_rows_matched": true["matched"],
        "application_mode_reached": s["application_mode_reached"],
        "weights_versions": len(s["weights_versions"]),
        "ticks": s["ticks"], "overruns": s["overruns"],
        "lateness_p99_us": round(s["lateness_us"].get("p99", float("nan")), 1),
        "lateness_max_us": round(s["lateness_us"].get("max", float("nan")), 1),
        "compute_p50_us": round(s.get("compute_us", {}).get("p50", float("nan")), 1),
        "compute_p99_us": round(s.get("compute_us", {}).get("p99", float("nan")), 1),
        "first_overruns": s.get("overrun_ticks", [])[:5],
        # what the filter ran with (the sweep's measurement) and what the tracker line saw
        "tracker_latency_s": s.get("tracker_latency_s"),
        "tracker_latency": s.get("tracker_latency"),
        "tracker": s.get("tracker", {}),
        "problems": s.get("problems", []),
    })
    return res


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[:argv.index("--")] if "--" in argv else argv
    p = parser(__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--loops", type=int, default=6)
    p.add_argument("--floor-s", type=float, default=20.0, help="seconds of each floor measurement")
    p.add_argument("--out", type=Path, help="keep the run folders here (default: a temporary one)")
    args = p.parse_args(own)
    result: dict[str, Any] = {"machine": machine_info(), "run_options": extra,
                              "floor": {"as_is": floor(args.floor_s, False),
                                        "latency_held": floor(args.floor_s, True),
                                        "never_sleeping": floor(args.floor_s, True, spin=True)},
                              "runs": []}
    with tempfile.TemporaryDirectory(prefix="tdcr-rt-") as tmp:
        base = args.out or Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        for i in range(args.runs):
            print(f"run {i + 1} of {args.runs} ...", file=sys.stderr, flush=True)
            result["runs"].append(one_run(base / f"run{i + 1}", args.loops, extra))
    rows = []
    for name, f in result["floor"].items():
        rows.append((f"floor ({name.replace('_', ' ')}): delays > 1 ms / > 4 ms",
                     f"{f['over_1ms']} / {f['over_period']} of {f['wakeups']} "
                     f"(max {f['max_ms']:.2f} ms)", "0 / 0 on a real-time PC",
                     "fifo" if f["sched_fifo"] else "normal priority"))
    for i, r in enumerate(result["runs"], 1):
        if "loops" not in r:
            rows.append((f"run {i}", f"exit {r['exit']}: {r.get('error', '')}", "completes", "no"))
            continue
        mv = " ".join(f"{x['mvdpe_mm']:.2f}{'A' if x['mode'] == 'APPLICATION' else ''}"
                      for x in r["loops"])
        tv = " ".join(f"{x['true_mvdpe_mm']:.2f}" for x in r["loops"])
        rows.append((f"run {i}: MVDPE per loop, mm (A: application mode after it)", mv,
                     "learning, no safety stop", "yes" if r["exit"] == 0 else "no"))
        rows.append((f"run {i}: true MVDPE per loop, mm (the simulator's truth)", tv,
                     "<= 1 % of the length once applied", ""))
        rows.append((f"run {i}: overruns / lateness p99, max (us)",
                     f"{r['overruns']} / {r['lateness_p99_us']:.0f}, {r['lateness_max_us']:.0f}",
                     "0 overruns", "yes" if r["overruns"] == 0 else "no"))
    print_rows("tdcr run --calibrate in real time (tdcr sim, no lockstep)", rows)
    if args.json:
        atomic_write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
