"""The paper's experiments on the simulated rig, all of them, with the goals checked.

    python -m benchmarks.experiments [--json PATH] [--out DIR] [--repeats 3] [--jobs 2]

Runs ``tdcr experiment all`` (free-space, transfer, constant-load, variable-load, closed-loop;
see ``tdcr.experiments``) through the real stack and writes, in ``--json``, the results:
``free_space``, ``transfer``, ``constant_load``, ``variable_load``, ``closed_loop`` keyed by
trajectory (and by model or condition), the paper's columns in snake case (each MVDPE /
MaxVDPE in mm with its ``true_...`` one, on the simulator's true tip), ``means``,
``wall_s`` for the whole suite, and the goals with what was measured. The sessions, the report
and the figures stay in ``--out`` (default: a new temporary folder, printed).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from benchmarks.report import machine_info, parser, print_rows, write_json

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    """Run the suite; print the goals beside the measurements; write JSON."""
    from tdcr.experiments.cli import run_and_report
    from tdcr.experiments.protocol import CCMINN_MODELS, TRAJECTORIES, SuiteOptions
    from tdcr.experiments.report import goals

    p = parser(__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, help="folder for the sessions, report and figures")
    p.add_argument("--repeats", type=int, default=SuiteOptions.repeats)
    p.add_argument("--jobs", type=int, default=SuiteOptions.jobs)
    p.add_argument("--closed-loop-repeats", type=int, default=SuiteOptions.closed_loop_repeats)
    p.add_argument("--loop-period-s", type=float, default=SuiteOptions.loop_period_s)
    p.add_argument("--trajectories", default=",".join(TRAJECTORIES))
    p.add_argument("--ccminn-model", default=SuiteOptions.ccminn_model, choices=CCMINN_MODELS,
                   help="the de novo CCMINN (ccminn-pull: with the pull input)")
    args = p.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="tdcr-experiments-"))
    opts = SuiteOptions(repeats=args.repeats, jobs=args.jobs, loop_period_s=args.loop_period_s,
                        closed_loop_repeats=args.closed_loop_repeats,
                        trajectories=tuple(args.trajectories.split(",")),
                        ccminn_model=args.ccminn_model)
    results = run_and_report(["all"], out, opts)
    checked = goals(results)
    print_rows("experiments: goals (issue 7) and what was measured (the true figure beside)",
               [(g["goal"], ("-" if g["measured"] is None else f"{g['measured']:.3f}") + (
                   "" if "true" not in g or g["measured"] is None else
                   " (true n/a)" if g["true"] is None else f" (true {g['true']:.3f})"),
                 "", "yes" if g["met"] else "NO") for g in checked])
    results["goals"] = checked
    results["machine"] = machine_info()
    results["out"] = str(out)
    write_json(args.json, results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
