"""Loop timing at 250 and 500 Hz: this project's CyclicTimer with a tick workload vs a C loop.

    python -m benchmarks.loop [--json PATH] [--seconds 20] [--chunk 2.5]
                              [--workload loop|ccminn|mlp] [--parts] [--cpu N] [--priority 50]
                              [--no-rt] [--spin-us 150]

For each rate, the project's loop (a thread running :class:`controller.loop.timing.CyclicTimer`
on the real clock, after ``realtime_setup`` and inside ``GcPause``, calling the tick workload)
and a minimal C loop (``benchmarks/loop_reference.c``: clock_nanosleep to absolute deadlines,
compiled here with the system compiler into a temporary directory) run in alternating chunks of
``--chunk`` s, ``--seconds`` s each in all, so both see the same machine. Figures per loop:
``lateness_us_p50``, ``lateness_us_p99``, ``lateness_us_max`` (wake-up after the deadline, us)
and ``overruns`` (ticks ending after the next deadline; missed ticks are skipped). Both loops
bin lateness the same way (``LatencyHistogram``). ``tick_compute_us_median`` / ``_p99``: work
inside one project tick, after the sleep: the wall time from the timer's wake-up to the end of
the tick (``CyclicTimer.compute``), the figure of the goal. Beside it, per tick, measured around
the workload in the loop thread: ``tick_cpu_us_median`` / ``_p99``, the thread's CPU time
(``time.thread_time_ns``: time the thread was preempted is not in it),
``tick_switched_ticks``, ticks during which the thread was switched out (``getrusage``
``RUSAGE_THREAD`` context switches), and ``tick_compute_us_p99_unswitched``, the wall p99 of the
others. The wall figure stays the headline: what a tick costs the cycle is its wall time. What
these tell on this VM: a tick after a few ms of other activity costs 3-4x the same tick called
back to back (``tick_back_to_back_us_*``), in CPU time too, with or without the sleep (spinning
the whole period does not help): its code and data have been evicted (the other vCPU and other
processes share the caches), so the cost of a tick grows with the number of distinct operations
it runs more than with their size. The VM stalls vCPUs now and then, and other load shows in
every figure (``load_avg_*`` is recorded): compare the two loops of one run.

The loop thread runs under ``torch.inference_mode()``, as ``ControlLoop.run`` does, so the model
takes its inference path. Pre-warm, as the loop does it (``--prewarm-us``, default the rig's
``loop.prewarm_us``; 0: off): the timer wakes that long before each deadline, calls the
workload's ``prewarm()`` (the model once on the last input) and spins to the deadline, so the
tick's model call finds its code in the caches; ``prewarm_us`` is in the JSON. The pre-warm is
before the deadline, so it is not in ``tick_compute``; one that runs late shows in the lateness.

The tick workload is pluggable: ``main(tick_factory=...)`` takes a callable returning
``tick(index, deadline_s)`` (with an optional ``close()``); the built-in ones are a scripted
~1k-parameter MLP forward plus a few numpy ops of filter and safety size (``mlp``), the project's
scripted CCMINN and the same numpy ops (``ccminn``), or, the default, the control loop's own
in-process tick work without the bus and serial I/O (``loop``: :mod:`benchmarks.loop_workload`;
``--parts`` adds the median and p99 of each of its steps as ``tick_parts_us``). The drives'
``tick()`` + ``poll()`` (python-can, five sends and about nine receives per cycle) are not in
it: ``benchmarks.bridge`` measures them (``tick_poll_us_*``).
``swap_overruns`` (overruns while a weight swap runs every second) and
``learner_update_ms_median`` (one FTRL update of a 100-pair pool) need the learner:
``main(swap=..., learner_update=...)`` takes them as callables; without them they are null.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.report import atomic_write_json, machine_info, parser, print_rows
from controller.loop.clock import RealClock
from controller.loop.latency_histogram import LatencyHistogram
from controller.loop.timing import CyclicTimer, GcPause, RealtimeReport, realtime_setup
from controller.model_names import DEFAULT_INVERSE_MODEL

Tick = Callable[[int, float], object]
TickFactory = Callable[[], Tick]

RATES_HZ = (250.0, 500.0)
FIGURE_KEYS = ("lateness_us_p50", "lateness_us_p99", "lateness_us_max", "overruns")
GOAL_P99_RATIO = 1.5  # project lateness p99 within this times the C loop's, same run
GOAL_TICK_P99_US = 500.0
GOAL_LEARNER_MS = 200.0
REFERENCE_SOURCE = Path(__file__).with_name("loop_reference.c")
WARMUP_TICKS = 50  # per loop thread, untimed: scripted graphs and caches warm in that thread

log = logging.getLogger(__name__)


# --- tick workloads ---------------------------------------------------------------------------

def _numpy_step() -> Callable[[np.ndarray], None]:
    """A few numpy ops of the tick's size: 6-state filter predict, clip and rate limit (mm)."""
    dt = 0.004
    F = np.eye(6)
    F[0:3, 3:6] = dt * np.eye(3)
    Q = np.eye(6) * 1e-3
    x = np.zeros(6)
    P = np.eye(6)
    last = np.zeros(4)
    step = np.zeros(4)

    def run(cmd: np.ndarray) -> None:
        x[:] = F @ x
        P[:] = F @ P @ F.T + Q
        np.clip(cmd, -20.0, 20.0, out=cmd)
        np.subtract(cmd, last, out=step)
        np.clip(step, -0.06, 0.06, out=step)
        np.add(last, step, out=last)

    return run


def _model_tick(model: Any) -> Tick:
    """tick(k, t): a circle setpoint -> ``model`` (1, 2) -> (1, 4) -> numpy post-processing."""
    import torch

    inp = torch.zeros(1, 2)
    inp_np = inp.numpy()
    post = _numpy_step()
    omega = 2.0 * math.pi / 10.0  # one 10 s loop of a 40 mm circle

    def tick(k: int, t: float) -> None:
        a = omega * k * 0.004
        inp_np[0, 0] = 40.0 * math.cos(a)
        inp_np[0, 1] = 40.0 * math.sin(a)
        out = model(inp)
        post(out.numpy()[0].astype(np.float64))

    tick.prewarm = lambda: model(inp)  # type: ignore[attr-defined]  # see --prewarm-us
    return tick


def mlp_tick() -> Tick:
    """A scripted 2-28-28-4 tanh MLP (1,012 parameters) and numpy ops, warmed up."""
    import torch
    from torch import nn

    torch.set_num_threads(1)  # as the loop process runs it
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(2, 28), nn.Tanh(), nn.Linear(28, 28), nn.Tanh(),
                        nn.Linear(28, 4)).eval()
    for p in net.parameters():
        p.requires_grad_(False)
    scripted = torch.jit.script(net)
    tick = _model_tick(scripted)
    for k in range(30):
        tick(k, 0.0)
    return tick


def ccminn_tick() -> Tick:
    """The project's CCMINN (seed 0, default rig), scripted and warmed, and numpy ops."""
    import torch

    from controller.models import make_inverse_model, script_and_warm
    from controller.rig_config import load_rig

    torch.set_num_threads(1)
    rig = load_rig()
    model = make_inverse_model(DEFAULT_INVERSE_MODEL, rig.robot.length_mm,
                               rig.robot.tendon_radius_mm, 0)
    scripted = script_and_warm(model, torch.tensor([[42.0, -17.0]]), warmup=30)
    return _model_tick(scripted)


def loop_tick(time_parts: bool = False) -> Tick:
    """The control loop's in-process tick work (:class:`benchmarks.loop_workload.LoopWorkload`)."""
    from benchmarks.loop_workload import LoopWorkload

    return LoopWorkload(time_parts=time_parts)


WORKLOADS: dict[str, TickFactory] = {"mlp": mlp_tick, "ccminn": ccminn_tick, "loop": loop_tick}


# --- the project's loop -----------------------------------------------------------------------

@dataclass
class LoopTally:
    """Accumulated figures of one loop over several chunks (lateness and compute in us)."""

    lateness: LatencyHistogram = field(default_factory=LatencyHistogram)
    compute: LatencyHistogram = field(default_factory=LatencyHistogram)
    ticks: int = 0
    overruns: int = 0
    skipped: int = 0

    def figures(self) -> dict[str, Any]:
        """The four keys of ``rates -> RATE -> LOOP``."""
        h = self.lateness
        if h.count == 0:  # the loop did not run (e.g. no C compiler)
            return dict.fromkeys(FIGURE_KEYS)
        return {"lateness_us_p50": h.percentile(50), "lateness_us_p99": h.percentile(99),
                "lateness_us_max": h.max_us, "overruns": self.overruns}

    def details(self) -> dict[str, Any]:
        """Counts and summaries beside the figures."""
        return {"ticks": self.ticks, "skipped": self.skipped, "lateness": self.lateness.summary()}


@dataclass
class TickMeter:
    """Per-tick CPU time (us), context switches and the wall time of unswitched ticks (us)."""

    cpu: LatencyHistogram = field(default_factory=LatencyHistogram)
    wall_unswitched: LatencyHistogram = field(default_factory=LatencyHistogram)
    switched: int = 0
    ticks: int = 0

    def wrap(self, tick: Tick) -> Tick:
        """``tick`` measured: thread CPU time, and whether the thread was switched out."""
        tc = time.thread_time_ns
        tw = time.perf_counter_ns
        usage = resource.getrusage
        who = resource.RUSAGE_THREAD

        def metered(k: int, t: float) -> None:
            r0 = usage(who)
            c0 = tc()
            w0 = tw()
            tick(k, t)
            w1 = tw()
            c1 = tc()
            r1 = usage(who)
            self.ticks += 1
            self.cpu.record_us((c1 - c0) * 1e-3)
            if r1.ru_nivcsw != r0.ru_nivcsw or r1.ru_nvcsw != r0.ru_nvcsw:
                self.switched += 1
            else:
                self.wall_unswitched.record_us((w1 - w0) * 1e-3)

        return metered

    def figures(self) -> dict[str, Any]:
        """The JSON keys (None when nothing was measured)."""
        cpu, un = self.cpu, self.wall_unswitched
        return {"tick_cpu_us_median": cpu.percentile(50) if cpu.count else None,
                "tick_cpu_us_p99": cpu.percentile(99) if cpu.count else None,
                "tick_switched_ticks": self.switched, "tick_metered_ticks": self.ticks,
                "tick_compute_us_p99_unswitched": un.percentile(99) if un.count else None}


def _inference_mode() -> contextlib.AbstractContextManager:
    """``torch.inference_mode()`` as ``ControlLoop.run`` holds it (a no-op without torch)."""
    torch = sys.modules.get("torch")
    return torch.inference_mode() if torch is not None else contextlib.nullcontext()


@dataclass(frozen=True)
class RtOptions:
    """Real-time measures both loops ask for (priority 0: none)."""

    priority: int = 50
    cpu: int | None = None


def _prefixed(between: Callable[[int], object], tick: Tick) -> Tick:
    def work(k: int, t: float) -> None:
        between(k)
        tick(k, t)

    return work


def run_project_chunk(tick: Tick, rate_hz: float, seconds: float, tally: LoopTally,
                      rt: RtOptions, spin_s: float, warn: bool = True,
                      between: Callable[[int], object] | None = None,
                      warmup: int = WARMUP_TICKS,
                      meter: TickMeter | None = None,
                      prewarm_s: float = 0.0) -> RealtimeReport | None:
    """Run the timer with ``tick`` for ``seconds`` in a fresh loop thread; add to ``tally``.

    The thread first calls ``tick`` ``warmup`` times untimed (caches and scripted graphs warm).
    ``between(k)``, when given, runs at the start of tick k inside the measured work (the place
    where the loop adopts a new weights version). ``meter``, when given, measures each tick's
    CPU time and context switches. ``prewarm_s`` > 0: the timer wakes that long before each
    deadline and calls ``tick.prewarm()`` (when the tick has one), as ``ControlLoop`` does with
    ``loop.prewarm_us``. Returns the thread's real-time report.
    """
    result: dict[str, Any] = {}

    def body() -> None:
        try:
            report = None
            if rt.priority > 0 or rt.cpu is not None:
                report = realtime_setup(cpu=rt.cpu, priority=max(rt.priority, 1),
                                        sched_fifo=rt.priority > 0, lock_memory=rt.priority > 0,
                                        warn=warn)
            with _inference_mode():
                for k in range(warmup):
                    tick(k, 0.0)
                timer = CyclicTimer(rate_hz, RealClock(spin_s), spin_s=spin_s,
                                    lateness=tally.lateness, compute=tally.compute,
                                    prewarm=getattr(tick, "prewarm", None), prewarm_s=prewarm_s)
                n = max(1, round(seconds * rate_hz))
                measured = tick if meter is None else meter.wrap(tick)
                work = measured if between is None else _prefixed(between, measured)
                with GcPause() as gcp:
                    timer.run(work, n_ticks=n, gap=gcp.gap)
            tally.ticks += timer.ticks
            tally.overruns += timer.overruns
            tally.skipped += timer.skipped
            result["report"] = report
        except BaseException as exc:  # surfaced in the calling thread
            result["error"] = exc

    th = threading.Thread(target=body, name=f"loop-{rate_hz:g}Hz", daemon=True)
    th.start()
    th.join()
    if "error" in result:
        raise result["error"]
    return result["report"]


def back_to_back_us(tick: Tick, calls: int = 2000) -> np.ndarray:
    """Wall time in us of ``calls`` calls of ``tick`` in a row (caches warm), this thread."""
    out = np.empty(calls)
    clock = time.perf_counter
    with _inference_mode():
        for k in range(calls):
            t0 = clock()
            tick(k, 0.0)
            out[k] = clock() - t0
    return out * 1e6


# --- the C reference --------------------------------------------------------------------------

def find_compiler() -> str | None:
    """The system C compiler: $CC, else cc, else gcc."""
    cc = os.environ.get("CC")
    if cc and shutil.which(cc):
        return shutil.which(cc)
    return shutil.which("cc") or shutil.which("gcc")


def compile_reference(workdir: Path, compiler: str) -> Path:
    """Copy ``loop_reference.c`` into ``workdir`` and compile it; returns the executable."""
    src = workdir / "loop_reference.c"
    src.write_text(REFERENCE_SOURCE.read_text())
    exe = workdir / "loop_reference"
    proc = subprocess.run([compiler, "-O2", "-o", str(exe), str(src), "-lm"],
                          capture_output=True, text=True, timeout=120)
    if proc.returncode != 0:
        raise RuntimeError(f"compiling the C reference loop with {compiler} failed:\n"
                           f"{proc.stderr.strip()}")
    return exe


def run_reference_chunk(exe: Path, rate_hz: float, seconds: float, tally: LoopTally,
                        rt: RtOptions) -> dict[str, Any]:
    """Run the C loop for ``seconds``; add its histogram to ``tally``; returns its flags."""
    h = tally.lateness
    args = [str(exe), f"{rate_hz:g}", f"{seconds:g}", f"{h.lo_us:g}", f"{h.hi_us:g}",
            str(h.bins_per_decade), str(h.n_log_bins), str(rt.priority),
            str(-1 if rt.cpu is None else rt.cpu)]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=seconds + 60)
    if proc.returncode != 0:
        raise RuntimeError(f"C reference loop failed ({proc.returncode}): {proc.stderr.strip()}")
    out = json.loads(proc.stdout)
    chunk = LatencyHistogram.from_counts(out["counts"], lo_us=h.lo_us, hi_us=h.hi_us,
                                         bins_per_decade=h.bins_per_decade, min_us=out["min_us"],
                                         max_us=out["max_us"], sum_us=out["sum_us"])
    h.merge(chunk)
    tally.ticks += int(out["ticks"])
    tally.overruns += int(out["overruns"])
    tally.skipped += int(out["skipped"])
    return {k: out[k] for k in ("sched_fifo", "memory_locked", "pinned")}


# --- hooks for the learner's figures ----------------------------------------------------------

SWAP_TICK_OVERRUNS: list[int] = []  # overruns of the ticks right after a swap, per swap run

def measure_swap_overruns(tick: Tick, swap: Callable[[], object], rate_hz: float,
                          seconds: float, rt: RtOptions, spin_s: float,
                          every_s: float = 1.0, prewarm_s: float = 0.0) -> int:
    """Overruns of the project loop while ``swap()`` runs at the start of a tick every_s s."""
    every = max(1, round(every_s * rate_hz))
    tally = LoopTally()
    attributed = {"n": 0, "before": -1, "next": 0}

    def between(k: int) -> None:
        if attributed["before"] >= 0:  # the tick after a swap has ended
            attributed["n"] += tally.overruns > attributed["before"]
            attributed["before"] = -1
        # the first tick at or after each every_s boundary: an overrun's skipped ticks may
        # step over the boundary's own index
        if k >= attributed["next"]:
            attributed["next"] += every * ((k - attributed["next"]) // every + 1)
            attributed["before"] = tally.overruns
            swap()

    run_project_chunk(tick, rate_hz, seconds, tally, rt, spin_s, warn=False, between=between,
                      prewarm_s=prewarm_s)
    SWAP_TICK_OVERRUNS.append(attributed["n"])
    return tally.overruns


def measure_learner_update_ms(update: Callable[[], object], repeats: int = 10) -> float:
    """Median wall time in ms of ``update()`` (one FTRL update of a full pool), after one."""
    update()
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        update()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


# --- the run ----------------------------------------------------------------------------------

def measure_rates(tick: Tick, seconds: float, chunk_s: float, rt: RtOptions, spin_s: float,
                  exe: Path | None, prewarm_s: float = 0.0) -> dict[str, Any]:
    """Alternate project and C chunks per rate; returns tallies and real-time reports."""
    rounds = max(1, math.ceil(seconds / chunk_s - 1e-9))
    chunk = seconds / rounds
    tallies: dict[str, dict[str, LoopTally]] = {}
    rt_project: RealtimeReport | None = None
    rt_c: dict[str, Any] | None = None
    compute = LatencyHistogram()
    meter = TickMeter()
    first = True
    for rate in RATES_HZ:
        proj, ref = LoopTally(compute=compute), LoopTally()
        tallies[f"{rate:g}"] = {"project": proj, "c_reference": ref}
        for r in range(rounds):
            order = ("p", "c") if r % 2 == 0 else ("c", "p")
            for which in order:
                if which == "p":
                    rep = run_project_chunk(tick, rate, chunk, proj, rt, spin_s, warn=first,
                                            meter=meter, prewarm_s=prewarm_s)
                    first = False
                    rt_project = rt_project or rep
                elif exe is not None:
                    rt_c = run_reference_chunk(exe, rate, chunk, ref, rt)
    return {"tallies": tallies, "compute": compute, "meter": meter, "rounds": rounds,
            "chunk_s": chunk, "rt_project": rt_project, "rt_c": rt_c}


def _fmt(v: float | None, digits: int = 1) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}"


def main(argv: list[str] | None = None, *, tick_factory: TickFactory | None = None,
         swap: Callable[[], object] | None = None,
         learner_update: Callable[[], object] | None = None) -> int:
    """Run the benchmark; see the module docstring. The keywords are the pluggable parts."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    p = parser(__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=20.0,
                   help="run time of each loop at each rate, s (default 20)")
    p.add_argument("--chunk", type=float, default=2.5,
                   help="length of one alternation chunk, s (default 2.5)")
    p.add_argument("--workload", choices=sorted(WORKLOADS), default="loop",
                   help="tick content (default loop: the control loop's in-process work)")
    p.add_argument("--parts", action="store_true",
                   help="time each step of the loop workload (tick_parts_us)")
    p.add_argument("--cpu", type=int, default=None, help="pin both loops to this CPU")
    p.add_argument("--priority", type=int, default=50, help="SCHED_FIFO priority (1..99)")
    p.add_argument("--no-rt", action="store_true", help="ask for no real-time measures")
    p.add_argument("--spin-us", type=float, default=150.0,
                   help="the project loop spins this long before a deadline, us")
    p.add_argument("--prewarm-us", type=float, default=None,
                   help="wake this long before a deadline and call the model once, us "
                        "(default: the rig's loop.prewarm_us; 0: off)")
    p.add_argument("--swap-seconds", type=float, default=10.0,
                   help="run time of the weight-swap run, s (when a swap hook is given)")
    args = p.parse_args(argv)
    if not (args.seconds > 0 and math.isfinite(args.seconds)):
        p.error("--seconds must be a positive number of seconds")
    if not (args.chunk > 0 and math.isfinite(args.chunk)):
        p.error("--chunk must be a positive number of seconds")
    if not 1 <= args.priority <= 99:
        p.error("--priority must be in 1..99")
    if not 0 <= args.spin_us < 2000:
        p.error("--spin-us must be in [0, 2000)")
    rt = RtOptions(priority=0 if args.no_rt else args.priority, cpu=args.cpu)
    spin_s = args.spin_us * 1e-6
    if args.prewarm_us is None:
        from controller.rig_config import load_rig

        args.prewarm_us = load_rig().loop.prewarm_us
    if not 0 <= args.prewarm_us < 2000:
        p.error("--prewarm-us must be in [0, 2000)")

    if args.parts and (tick_factory is not None or args.workload != "loop"):
        p.error("--parts needs --workload loop")
    if tick_factory is not None:
        tick = tick_factory()
    elif args.workload == "loop":
        tick = loop_tick(time_parts=args.parts)
    else:
        tick = WORKLOADS[args.workload]()
    try:
        return _run(args, tick, tick_factory, swap, learner_update, rt, spin_s)
    finally:
        close = getattr(tick, "close", None)
        if close is not None:
            close()


def _run(args: Any, tick: Tick, tick_factory: TickFactory | None,
         swap: Callable[[], object] | None, learner_update: Callable[[], object] | None,
         rt: RtOptions, spin_s: float) -> int:
    load_before = os.getloadavg()
    hot = back_to_back_us(tick)
    parts_of = getattr(tick, "parts", None)
    if parts_of is not None:  # the parts of the paced ticks only
        for h in parts_of.values():
            h.reset()
    notes: dict[str, str] = {}
    compiler = find_compiler()
    with tempfile.TemporaryDirectory(prefix="tdcr-loop-bench-") as tmp:
        exe = None
        if compiler is None:
            notes["c_reference"] = "no C compiler (cc, gcc or $CC) found: C figures are null"
        else:
            exe = compile_reference(Path(tmp), compiler)
        m = measure_rates(tick, args.seconds, args.chunk, rt, spin_s, exe,
                          prewarm_s=args.prewarm_us * 1e-6)
    compute: LatencyHistogram = m["compute"]
    out: dict[str, Any] = {
        "machine": machine_info(), "seconds_per_loop": args.seconds, "chunk_s": m["chunk_s"],
        "rounds": m["rounds"],
        "workload": args.workload if tick_factory is None else getattr(
            tick_factory, "__name__", "custom"),
        "spin_us": args.spin_us, "prewarm_us": args.prewarm_us, "compiler": compiler,
        "rates": {r: {k: t.figures() for k, t in loops.items()}
                  for r, loops in m["tallies"].items()},
        "tick_compute_us_median": compute.percentile(50),
        "tick_compute_us_p99": compute.percentile(99),
        **m["meter"].figures(),
        # context: the same tick called back to back (warm caches), and the machine's load
        "tick_back_to_back_us_median": float(np.median(hot)),
        "tick_back_to_back_us_p99": float(np.percentile(hot, 99)),
        "load_avg_before": list(load_before), "load_avg_after": list(os.getloadavg()),
    }
    if swap is not None:
        out["swap_overruns"] = measure_swap_overruns(tick, swap, RATES_HZ[0], args.swap_seconds,
                                                     rt, spin_s,
                                                     prewarm_s=args.prewarm_us * 1e-6)
        out["swap_tick_overruns"] = SWAP_TICK_OVERRUNS[-1]
        notes["swap_overruns"] = ("all overruns of the run; swap_tick_overruns: those of the ticks "
                                  "right after a swap (a VM stall elsewhere is not the swap's)")
    else:
        out["swap_overruns"] = None
        notes["swap_overruns"] = ("no weight-swap hook given (main(swap=...)): needs the "
                                  "learner's shared-memory hot swap")
    if learner_update is not None:
        out["learner_update_ms_median"] = measure_learner_update_ms(learner_update)
    else:
        out["learner_update_ms_median"] = None
        notes["learner_update_ms_median"] = ("no learner hook given (main(learner_update=...)): "
                                             "needs the FTRL learner")
    rtp: RealtimeReport | None = m["rt_project"]
    out["realtime"] = {"project": rtp.as_dict() if rtp else None, "c_reference": m["rt_c"]}
    out["details"] = {r: {k: t.details() for k, t in loops.items()}
                      for r, loops in m["tallies"].items()}
    out["tick_compute"] = compute.summary()
    summary = getattr(tick, "parts_summary", None)
    if summary is not None and summary() is not None:
        out["tick_parts_us"] = summary()
    out["goals"] = {"lateness_p99_ratio_max": GOAL_P99_RATIO,
                    "tick_compute_us_p99_max": GOAL_TICK_P99_US, "swap_overruns": 0,
                    "learner_update_ms_median_max": GOAL_LEARNER_MS}
    out["notes"] = notes
    print_rows(f"Loop timing (us), {m['rounds']} alternating chunks of {m['chunk_s']:.2f} s "
               f"per loop and rate", _rows(out))
    if args.json:
        atomic_write_json(args.json, out)
    return 0


def _rows(out: dict[str, Any]) -> list[tuple[str, str, str, str]]:
    rows = []
    for rate, loops in out["rates"].items():
        proj, ref = loops["project"], loops["c_reference"]
        for key in ("lateness_us_p50", "lateness_us_p99", "lateness_us_max", "overruns"):
            ok = ""
            if key == "lateness_us_p99" and ref[key] is not None:
                ok = "yes" if proj[key] <= GOAL_P99_RATIO * ref[key] else "NO"
            digits = 0 if key == "overruns" else 1
            rows.append((f"{rate} Hz {key}", _fmt(proj[key], digits),
                         f"C {_fmt(ref[key], digits)}"
                         + (f" (goal <= {GOAL_P99_RATIO:g}x)" if ok else ""), ok))
    for key in ("tick_compute_us_median", "tick_compute_us_p99", "tick_cpu_us_median",
                "tick_cpu_us_p99", "tick_compute_us_p99_unswitched",
                "tick_back_to_back_us_median", "tick_back_to_back_us_p99"):
        goal = key == "tick_compute_us_p99"
        ok = ("yes" if out[key] < GOAL_TICK_P99_US else "NO") if goal else ""
        rows.append((key, _fmt(out[key]), f"< {GOAL_TICK_P99_US:g}" if goal else "", ok))
    rows.append(("tick_switched_ticks (thread switched out)",
                 f"{out['tick_switched_ticks']} of {out['tick_metered_ticks']}", "", ""))
    for name, fig in (out.get("tick_parts_us") or {}).items():
        rows.append((f"  part {name} median / p99", f"{fig['us_median']:.1f} / "
                     f"{fig['us_p99']:.1f}", "", ""))
    la, lb = out["load_avg_before"][0], out["load_avg_after"][0]
    rows.append(("load average (1 min) before / after", f"{la:.2f} / {lb:.2f}",
                 "> 2 on 2 vCPUs: other load in every figure", ""))
    sw = out["swap_overruns"]
    rows.append(("swap_overruns", "n/a" if sw is None else str(sw), "0",
                 "" if sw is None else ("yes" if sw == 0 else "NO")))
    if "swap_tick_overruns" in out:
        rows.append(("swap_tick_overruns (ticks after a swap)", str(out["swap_tick_overruns"]),
                     "0", "yes" if out["swap_tick_overruns"] == 0 else "NO"))
    lu = out["learner_update_ms_median"]
    rows.append(("learner_update_ms_median", _fmt(lu), f"< {GOAL_LEARNER_MS:g}",
                 "" if lu is None else ("yes" if lu < GOAL_LEARNER_MS else "NO")))
    return rows


if __name__ == "__main__":
    from benchmarks.learner import loop_benchmark_hooks

    _swap, _update, _close = loop_benchmark_hooks()
    try:
        code = main(swap=_swap, learner_update=_update)
    finally:
        _close()
    sys.exit(code)
