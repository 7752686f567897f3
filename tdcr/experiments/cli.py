"""``tdcr experiment NAME [NAME ...] | all``: the paper's experiments on the simulated rig.

    tdcr experiment free-space [--repeats 3] [--jobs 2] [--out DIR] [--loop-period-s 10]
    tdcr experiment all

Names: free-space, transfer, constant-load, variable-load, closed-loop (an experiment also runs
what it needs: ``transfer`` runs ``free-space`` first). Writes into ``--out`` (default
``experiments/YYYYmmdd-HHMMSS``): ``results.json``, ``report.md``, ``figures/*.png``, the
calibration, and every session's run folder under ``sessions/``. Exit status 0 when every
session completed, 1 when one did not (the report names it), 2 for bad arguments.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from tdcr.experiments.protocol import CCMINN_MODELS, EXPERIMENTS, TRAJECTORIES, SuiteOptions

__all__ = ["main", "run_and_report", "true_per_loop", "write_outputs"]


def write_outputs(out: Path, results: dict[str, Any], done: dict | None = None,
                  trajectories: tuple[str, ...] = TRAJECTORIES) -> dict[str, Path]:
    """report.md and figures/ for ``results`` (figures need the sessions, ``done``)."""
    from controller.records.atomic_io import atomic_write_bytes
    from tdcr.experiments.figures import write_figures
    from tdcr.experiments.report import render_report

    figs = write_figures(out / "figures", done, results, trajectories) if done else []
    report = out / "report.md"
    atomic_write_bytes(report, render_report(results, [p.name for p in figs]).encode())
    return {"report": report, "results": out / "results.json",
            **{p.stem: p for p in figs}}


def main(argv: list[str] | None = None) -> int:
    """CLI of ``tdcr experiment``."""
    p = argparse.ArgumentParser("tdcr experiment", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n".join(__doc__.splitlines()[2:]))
    p.add_argument("names", nargs="+", metavar="NAME",
                   help=f"{', '.join(EXPERIMENTS)} or all")
    p.add_argument("--rig", help="rig file (default: the shipped example rig)")
    p.add_argument("--out", type=Path, help="output folder (default experiments/<time>)")
    d = SuiteOptions()
    p.add_argument("--repeats", type=int, default=d.repeats, help="repeats per trajectory "
                   f"(default {d.repeats}, as in the paper)")
    p.add_argument("--jobs", type=int, default=d.jobs,
                   help=f"sessions run at once (default {d.jobs})")
    p.add_argument("--loop-period-s", type=float, default=d.loop_period_s,
                   help=f"time per trajectory loop (default {d.loop_period_s:g} s)")
    p.add_argument("--closed-loop-repeats", type=int, default=d.closed_loop_repeats,
                   help="repeats of the closed-loop sessions (default "
                        f"{d.closed_loop_repeats}; at most --repeats)")
    p.add_argument("--max-loops", type=int, default=d.max_loops,
                   help=f"learning loops at most (default {d.max_loops})")
    p.add_argument("--trajectories", default=",".join(d.trajectories),
                   help="comma-separated subset of circle,rectangle,triangle")
    p.add_argument("--ccminn-model", default=d.ccminn_model, choices=CCMINN_MODELS,
                   help=f"the de novo CCMINN (default {d.ccminn_model}: with the pull input, "
                        "docs/models.md; ccminn: the paper's input)")
    args = p.parse_args(argv)
    from tdcr.experiments.protocol import resolve_names

    try:
        names = resolve_names(args.names)
        opts = SuiteOptions(repeats=args.repeats, jobs=args.jobs,
                            loop_period_s=args.loop_period_s, max_loops=args.max_loops,
                            closed_loop_repeats=args.closed_loop_repeats,
                            trajectories=tuple(t.strip() for t in args.trajectories.split(",")),
                            ccminn_model=args.ccminn_model)
    except ValueError as exc:
        print(f"tdcr experiment: {exc}", file=sys.stderr)
        return 2
    out = args.out or Path("experiments") / time.strftime("%Y%m%d-%H%M%S")
    results = run_and_report(names, out, opts, args.rig)
    return 1 if results.get("failed_sessions") else 0


def true_per_loop(res: Any) -> list[float | None]:
    """A finished session's true MVDPE per loop, mm (None where not joined: "n/a")."""
    from tdcr.experiments.tables import loop_true

    return [(loop_true(res.truth, i) or {}).get("true_mvdpe_mm")
            for i in range(len(res.summary["loops"]))]


def run_and_report(names: list[str], out: Path, opts: SuiteOptions,
                   rig_path: str | None = None) -> dict[str, Any]:
    """Run the suite with a progress line per session, write the report; the results."""
    from rich.console import Console

    from tdcr.experiments import suite
    from tdcr.experiments.report import goals

    console = Console()
    t0 = time.monotonic()
    count = {"n": 0}

    def progress(text: str, res) -> None:
        if res is None:
            console.print(f"[bold]{time.monotonic() - t0:7.1f} s[/] {text}")
            return
        count["n"] += 1
        s = res.session
        if res.ok:
            loops = res.summary["loops"]
            errs = " ".join(f"{r['mvdpe_mm']:.2f}" for r in loops)
            true = " ".join("n/a" if t is None else f"{t:.2f}" for t in true_per_loop(res))
            text = (f"MVDPE per loop {errs} mm (true {true}); "
                    f"{res.summary['stop']['reason'].lower()}")
        else:
            text = f"[red]failed[/]: {res.error[:200]}"
        console.print(f"{time.monotonic() - t0:7.1f} s  #{count['n']} {s.experiment}/{s.key} "
                      f"({res.wall_s:.0f} s): {text}")

    console.print(f"tdcr experiment: {', '.join(names)} -> {out}")
    results = suite.run_suite(names, out, opts, rig_path, progress=progress,
                              keep_sessions=True)
    done = results.pop("_sessions")
    paths = write_outputs(out, results, done, opts.trajectories)
    for g in goals(results):
        mark = "[green]met[/]" if g["met"] else "[red]missed[/]"
        v = g["measured"]
        true = "" if "true" not in g or v is None else \
            f" (true {'n/a' if g['true'] is None else round(g['true'], 3)})"
        console.print(f"  {g['goal']}: {v if v is None else round(v, 3)}{true} {mark}")
    console.print(f"report: {paths['report']}; results: {paths['results']}")
    return results


if __name__ == "__main__":
    raise SystemExit(main())
