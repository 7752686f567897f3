"""One experiment session: ``tdcr sim --lockstep`` and ``tdcr run`` as separate processes.

A session is one run of the real stack (controller, its learner, the emulated rig) for one
trajectory, model and condition: the simulator is started with the condition's plant settings
(``--set plant.payload_g=50`` ...), ``tdcr run`` is started against it as a subprocess with the
suite's calibration (or forked from a ``ControllerHost`` that has imported the controller
already: :mod:`tdcr.experiments.controller_host`), and its run folder (``summary.json``,
``run_log.csv``, weights) is the session's result. The simulator also writes its truth log
into that folder (``truth_log.csv``, ``tdcr sim --truth-log``: the true tip, which the
controller never reads); after the run the session joins it with the run log
(:func:`simulator.truth_log.truth_figures`, kept as ``truth_figures.json`` and
:attr:`SessionResult.truth`), so every tracker figure has its true one beside it. Sessions
are independent processes, so :func:`run_sessions` runs several at once (``jobs``); a failed
session is recorded with its reason, never silently dropped.
"""

from __future__ import annotations

import json
import subprocess
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from controller.model_names import DEFAULT_INVERSE_MODEL
from simulator.sim_process import SimProcess
from tdcr.experiments.controller_host import ControllerHost, run_cli, session_env

__all__ = ["CONTROLLER_SET", "TRUTH_FIGURES", "TRUTH_LOG", "Session", "SessionResult",
           "expected_loops", "join_truth", "run_session", "run_sessions", "session_env"]

#: the controller's settings in every session: the paper's limit protection (a model output
#: beyond the travel is clamped to the tendon limits, not held until the run stops), so an
#: unconverged model (the de novo FNN) keeps running and learning, as in the paper's Fig. 6
CONTROLLER_SET = ("safety.out_of_travel=clamp",)
RUN_TIMEOUT_S = 1800.0  # one session's wall-clock limit (a 10-loop session takes ~1-2 min)
#: loops a learning session with an open-loop run usually takes (the 1 % threshold in ~4 loops,
#: then the open-loop loop); only orders the sessions, longest first
TYPICAL_LEARNING_LOOPS = 5
TRUTH_LOG = "truth_log.csv"  # the simulator's truth log, in the session's folder
TRUTH_FIGURES = "truth_figures.json"  # its join with the run log (truth_figures)


@dataclass(frozen=True)
class Session:
    """What one session runs. ``key`` names it uniquely within the suite (its folder name).

    ``weights``: initial weights (safetensors) or None for the de novo ``model``;
    ``sim_set``: ``SECTION.KEY=VALUE`` plant overrides for the simulator only;
    ``stop_after_application``: loops in application mode after which the run ends (the
    paper's open-loop run after learning), 0: all ``loops``; ``trajectory_size``: ``KEY=MM``
    sizes of the trajectory (``tdcr run --trajectory-size``), () its default size;
    ``controller_set``: the ``tdcr run --set`` overrides (default :data:`CONTROLLER_SET`, the
    suite's; () runs the rig's own settings).
    """

    key: str
    experiment: str
    trajectory: str
    model: str = DEFAULT_INVERSE_MODEL
    condition: str = "free_space"
    repeat: int = 0
    loops: int = 10
    loop_period_s: float = 10.0
    learning: bool = True
    weights: Path | None = None
    stop_after_application: int = 1
    sim_set: tuple[str, ...] = ()
    closed_loop: bool = False
    fkm: Path | None = None
    trajectory_size: tuple[str, ...] = ()
    controller_set: tuple[str, ...] = CONTROLLER_SET

    def run_args(self, calibration: Path, out: Path, bus: str, pty: str) -> list[str]:
        """The ``tdcr run`` command line of this session."""
        args = ["run", "--calibration", str(calibration), "--bus", bus, "--tracker-port", pty,
                "--lockstep", "--quiet", "--out", str(out), "--trajectory", self.trajectory,
                "--loops", str(self.loops), "--loop-period-s", f"{self.loop_period_s:g}",
                "--seed", str(self.repeat), "--model", self.model,
                "--stop-after-application", str(self.stop_after_application),
                *(a for item in self.trajectory_size for a in ("--trajectory-size", item)),
                *(a for item in self.controller_set for a in ("--set", item))]
        if self.weights is not None:
            args += ["--weights", str(self.weights)]
        if not self.learning:
            args.append("--no-learning")
        if self.closed_loop:
            args += ["--closed-loop"] + (["--fkm", str(self.fkm)] if self.fkm else [])
        return args


@dataclass
class SessionResult:
    """A finished session: its run folder and summary, or the error that ended it.

    ``truth``: the run joined with the simulator's truth log (:func:`join_truth`: per loop
    the tracker's and the true figures, mm), None when it could not be joined (no truth log,
    as on a real rig; ``truth_error`` says why)."""

    session: Session
    out: Path
    summary: dict[str, Any] | None = None
    error: str = ""
    truth: dict[str, Any] | None = None
    truth_error: str = ""
    wall_s: float = 0.0
    exit_code: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.summary is not None and not self.error

    @property
    def weights_final(self) -> Path:
        return self.out / "weights_final.safetensors"

    @property
    def truth_log(self) -> Path:
        """The simulator's truth log of this session (it may not exist)."""
        return self.out / TRUTH_LOG


def join_truth(res: SessionResult, rig_path: str | None = None) -> None:
    """Join a finished session's run log with its truth log into ``res.truth`` (also written
    as ``truth_figures.json`` in its folder); on failure ``res.truth`` stays None and
    ``res.truth_error`` says why. Reporting only: the controller has finished by then."""
    from controller.records.atomic_io import atomic_write_json
    from controller.rig_config import RigConfigError, load_rig
    from simulator.truth_log import TruthLogError, truth_figures

    if not res.truth_log.exists():
        res.truth_error = f"no truth log ({res.truth_log.name})"
        return
    try:
        rig = load_rig(rig_path)
        truth = truth_figures(res.out, res.truth_log, rig)
    except (OSError, ValueError, KeyError, TruthLogError, RigConfigError) as exc:
        res.truth_error = f"{type(exc).__name__}: {exc}"
        return
    truth["counts_per_mm"] = rig.drives.counts_per_mm  # how the rows were matched
    res.truth = truth
    atomic_write_json(res.out / TRUTH_FIGURES, res.truth)


def expected_loops(session: Session) -> int:
    """Loops ``session`` will probably run (learning sessions usually stop early)."""
    if session.learning and session.stop_after_application:
        return min(session.loops, TYPICAL_LEARNING_LOOPS)
    return session.loops


def run_session(session: Session, calibration: Path, out: Path,
                rig_path: str | None = None, host: ControllerHost | None = None,
                sim_rig_path: str | None = None) -> SessionResult:
    """Run one session into ``out`` (created); never raises for a failed run (see ``error``).

    ``host``: fork ``tdcr run`` from this :class:`ControllerHost` (the controller already
    imported) instead of starting a new interpreter; the run is the same either way.
    ``sim_rig_path``: the simulator's rig file (and the truth join's) when it is not the
    controller's ``rig_path``: a plant whose ``[plant]`` the controller's file does not hold.
    """
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    res = SessionResult(session, out)
    sim_rig = sim_rig_path or rig_path
    sim_args = ["--lockstep", "--truth-log", str(res.truth_log),
                *(["--rig", sim_rig] if sim_rig else [])]
    for item in session.sim_set:
        sim_args += ["--set", item]
    console_path = out / "console.log"
    try:
        with SimProcess(*sim_args) as sp:
            cli = session.run_args(calibration, out, sp.bus, sp.pty)  # "run", options...
            if rig_path:
                cli[1:1] = ["--rig", rig_path]
            res.exit_code = run_cli(cli, console_path, host, RUN_TIMEOUT_S)
    except (RuntimeError, subprocess.TimeoutExpired, OSError) as exc:
        res.error = f"{type(exc).__name__}: {exc}"
    res.wall_s = time.monotonic() - t0
    summary_path = out / "summary.json"
    if summary_path.exists():
        res.summary = json.loads(summary_path.read_text())
        join_truth(res, sim_rig)  # after the simulator stopped: its truth log is complete
    elif not res.error:
        tail = console_path.read_text()[-2000:] if console_path.exists() else ""
        res.error = f"tdcr run exited with {res.exit_code} and no summary: {tail}"
    return res


def run_sessions(sessions: Sequence[Session], calibration: Path, root: Path, jobs: int = 1,
                 rig_path: str | None = None,
                 on_done: Callable[[SessionResult], None] | None = None,
                 host: ControllerHost | None = None) -> dict[str, SessionResult]:
    """Run ``sessions`` (``jobs`` at a time, the longest first, see :func:`expected_loops`),
    each into ``root/<experiment>/<key>``, ``tdcr run`` forked from ``host`` when given; the
    results keyed ``"<experiment>/<key>"``, in the order given."""
    if jobs < 1:
        raise ValueError(f"jobs = {jobs}: must be >= 1")
    names = [f"{s.experiment}/{s.key}" for s in sessions]
    if len(set(names)) != len(names):
        raise ValueError("two sessions share an experiment and key: "
                         f"{sorted(n for n in names if names.count(n) > 1)}")
    results: dict[str, SessionResult] = {}  # filled in this thread, as sessions finish

    def one(s: Session) -> SessionResult:
        return run_session(s, calibration, root / s.experiment / s.key, rig_path, host=host)

    # longest first: the last sessions of a stage, run while a job slot idles, are short ones
    order = sorted(sessions, key=expected_loops, reverse=True)
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(one, s) for s in order]
        for fut in as_completed(futures):
            r = fut.result()
            results[f"{r.session.experiment}/{r.session.key}"] = r
            if on_done is not None:
                on_done(r)
    return {n: results[n] for n in names}
