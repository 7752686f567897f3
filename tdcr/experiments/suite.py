"""Run experiments end to end: calibrate once, run the sessions in stages, collect the tables.

Stages (each waits for the one before, its sessions run ``jobs`` at a time):

1. calibration on ``tdcr sim --lockstep`` (tendon zeroing, registration), saved once and used by
   every session: each session's simulator starts from the same state;
2. ``free-space``;
3. ``transfer``, ``constant-load``, ``variable-load`` (from the free-space weights), and beside
   them the forward models for ``closed-loop`` (an MLP per repeat, fitted on the run logs of
   that repeat's free-space CCMINN sessions: actual cable lengths -> filtered tip);
4. ``closed-loop``.

Every session's ``tdcr run`` is forked from one :class:`ControllerHost` (torch and the
controller imported once, while the calibration runs) instead of a new interpreter each.

The output folder holds ``calibration.json``, ``sessions/<experiment>/<session>/`` (each a
``tdcr run`` folder with its console output), ``fkm/``, ``results.json``, ``report.md`` and
``figures/``. Every file is written atomically.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from controller.records.atomic_io import atomic_write_json
from controller.rig_config import RigConfig, load_rig
from tdcr.experiments.controller_host import ControllerHost
from tdcr.experiments.protocol import (
    CONDITIONS,
    SuiteOptions,
    closed_loop_sessions,
    experiment_key,
    free_space_sessions,
    load_sessions,
    resolve_names,
    transfer_sessions,
)
from tdcr.experiments.sessions import Session, SessionResult, run_sessions, session_env
from tdcr.experiments.tables import (
    LOAD_COLUMNS,
    OPEN_LOOP_COLUMNS,
    loop_true,
    mean_cell,
    mean_over,
    session_row,
    with_true,
)

__all__ = ["calibrate_once", "collect_results", "run_suite"]

FREE_COLUMNS = ("frmvdpe_pct", "lrmvdpe_pct", *with_true(("lmvdpe_mm",)), "reduction_pct",
                *OPEN_LOOP_COLUMNS, "loops_to_threshold", "loops_learning")
LOAD_ALL = (*LOAD_COLUMNS, *OPEN_LOOP_COLUMNS, "loops_to_threshold", "loops_learning",
            "fmvdpe_path_mm")
CLOSED_COLUMNS = (*OPEN_LOOP_COLUMNS, *with_true(("first_loop_mvdpe_mm", "feedforward_mvdpe_mm",
                                                  "feedforward_maxvdpe_mm")))


def calibrate_once(rig: RigConfig, path: Path, rig_path: str | None = None) -> Path:
    """Zero and register the simulated rig (``tdcr sim --lockstep``); the calibration file."""
    from calibration.calibrate import zero_and_register
    from calibration.result import CalibrationResult
    from calibration.rig_io import RigIO
    from simulator.sim_process import SimProcess, rig_on_sim

    args = ("--lockstep",) + (("--rig", rig_path) if rig_path else ())
    with SimProcess(*args) as sp, rig_on_sim(sp, rig) as (drives, client, tools):
        io = RigIO(drives, client, rig, lockstep=True, tools=tools)
        zero, reg = zero_and_register(io, rig)
        CalibrationResult.of(rig, zero, reg).save(path)
        drives.shutdown()
    return path


def _fit_fkms(rig: RigConfig, fs: Mapping[str, SessionResult], calibration: Path, out: Path,
              repeats: int) -> dict[int, Path]:
    """One MLP forward model per repeat from its free-space CCMINN run logs."""
    from calibration.fkm_data import fkm_pairs_from_run_log
    from calibration.result import CalibrationResult
    from controller.models.fkm import MLPForward
    from controller.models.fkm_file import save_fkm

    zero = CalibrationResult.load(calibration, rig).zero_mm
    s = rig.robot.length_mm
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[int, Path] = {}
    for r in range(repeats):
        logs = [res.out / "run_log.csv" for key, res in fs.items()
                if key.endswith(f"-ccminn-r{r}") and res.ok and (res.out / "run_log.csv").exists()]
        if not logs:
            continue
        pairs = [fkm_pairs_from_run_log(p, s, zero, every=5) for p in logs]
        lengths = np.concatenate([p[0] for p in pairs])
        tips = np.concatenate([p[1] for p in pairs])
        model = MLPForward(s, seed=r).fit(lengths, tips)
        paths[r] = save_fkm(out / f"fkm-r{r}.safetensors", model, rig.robot.tendon_radius_mm,
                            extra={"pairs": str(len(lengths)),
                                   "source": ",".join(str(p.parent.name) for p in logs)})
    return paths


def _rows(results: Mapping[str, SessionResult], threshold: float) -> dict[str, dict]:
    return {k: session_row(r.summary, threshold, r.truth) for k, r in results.items() if r.ok}


def collect_results(sessions: Mapping[str, Mapping[str, SessionResult]], o: SuiteOptions,
                    threshold_pct: float) -> dict[str, Any]:
    """The results dict (see ``benchmarks.experiments``) from the sessions of each experiment."""
    out: dict[str, Any] = {}
    means: dict[str, Any] = {}
    trajs = o.trajectories

    def cell(rows: dict[str, dict], prefix: str, cols) -> dict[str, Any]:
        return mean_cell([row for k, row in rows.items() if k.startswith(prefix)], cols)

    rows_of = {name: _rows(group, threshold_pct) for name, group in sessions.items()
               if name != "closed-loop"}
    if "free-space" in rows_of:
        rows = rows_of["free-space"]
        out["free_space"] = {t: {m: cell(rows, f"{t}-{m}-", FREE_COLUMNS)
                                 for m in ("ccminn", "fnn")} for t in trajs}
        means["free_space"] = {m: mean_over((out["free_space"][t][m] for t in trajs),
                                            FREE_COLUMNS) for m in ("ccminn", "fnn")}
    if "transfer" in rows_of:
        rows = rows_of["transfer"]
        out["transfer"] = {f"{a}->{b}": cell(rows, f"{a}-to-{b}-", OPEN_LOOP_COLUMNS)
                           for a in trajs for b in trajs if a != b}
        means["transfer"] = {a: mean_over((out["transfer"][f"{a}->{b}"] for b in trajs
                                           if b != a), OPEN_LOOP_COLUMNS) for a in trajs}
    for exp in ("constant-load", "variable-load"):
        if exp in rows_of:
            key = experiment_key(exp)
            out[key] = {t: cell(rows_of[exp], f"{t}-ccminn-", LOAD_ALL) for t in trajs}
            means[key] = mean_over(out[key].values(), LOAD_ALL)
    if "closed-loop" in sessions:
        rows = {}
        for k, r in sessions["closed-loop"].items():
            if not r.ok or not r.summary["loops"]:
                continue
            loops = r.summary["loops"]
            last = loops[-1]
            s = float(r.summary.get("length_mm") or 200.0)
            # the same model's pure feed-forward: the open-loop run after its learning
            ff = rows_of.get(r.session.condition.replace("_", "-"), {}).get(
                f"{r.session.trajectory}-ccminn-r{r.session.repeat}", {})
            t_last = loop_true(r.truth, len(loops) - 1) or {}
            t_first = loop_true(r.truth, 0) or {}
            rows[k] = {"mvdpe_mm": last["mvdpe_mm"], "rmvdpe_pct": last["rmvdpe_pct"],
                       "maxvdpe_mm": last["max_vdpe_mm"],
                       "rmaxvdpe_pct": 100.0 * last["max_vdpe_mm"] / s,
                       "first_loop_mvdpe_mm": loops[0]["mvdpe_mm"],
                       "feedforward_mvdpe_mm": ff.get("mvdpe_mm"),
                       "feedforward_maxvdpe_mm": ff.get("maxvdpe_mm"),
                       # the same on the true tip (None: not joined, "n/a")
                       "true_mvdpe_mm": t_last.get("true_mvdpe_mm"),
                       "true_maxvdpe_mm": t_last.get("true_max_vdpe_mm"),
                       "true_first_loop_mvdpe_mm": t_first.get("true_mvdpe_mm"),
                       "true_feedforward_mvdpe_mm": ff.get("true_mvdpe_mm"),
                       "true_feedforward_maxvdpe_mm": ff.get("true_maxvdpe_mm"),
                       "truth_joined": r.truth is not None,
                       "stop": r.summary["stop"]["text"],
                       "per_loop_mvdpe_mm": [x["mvdpe_mm"] for x in loops],
                       "per_loop_true_mvdpe_mm": [(loop_true(r.truth, i) or {}).get(
                           "true_mvdpe_mm") for i in range(len(loops))]}
        out["closed_loop"] = {t: {c: cell(rows, f"{c}-{t}-", CLOSED_COLUMNS)
                                  for c in CONDITIONS} for t in trajs}
        means["closed_loop"] = {c: mean_over((out["closed_loop"][t][c] for t in trajs),
                                             CLOSED_COLUMNS) for c in CONDITIONS}
    out["means"] = means
    return out


def _run_stages(todo: list[str], o: SuiteOptions, rig: RigConfig, calibration: Path, out: Path,
                rig_path: str | None, say: Callable[[str, SessionResult | None], None],
                host: ControllerHost) -> tuple[dict[str, dict[str, SessionResult]],
                                               dict[str, float]]:
    """The stages of :func:`run_suite`: the sessions of each experiment, and the stage walls."""
    sroot = out / "sessions"
    done: dict[str, dict[str, SessionResult]] = {}
    walls: dict[str, float] = {}
    live = host if host.running else None  # a host that failed to start: plain subprocesses

    def stage(sessions: dict[str, list[Session]]) -> None:
        flat = [s for group in sessions.values() for s in group]
        if not flat:
            return
        say(f"{len(flat)} sessions: " + ", ".join(f"{k} {len(v)}" for k, v in sessions.items()),
            None)
        ts = time.monotonic()
        res = run_sessions(flat, calibration, sroot, o.jobs, rig_path,
                           on_done=lambda r: say("", r), host=live)
        for name, group in sessions.items():
            done[name] = {s.key: res[f"{s.experiment}/{s.key}"] for s in group}
        walls[" + ".join(sessions)] = time.monotonic() - ts

    if "free-space" in todo:
        stage({"free-space": free_space_sessions(o)})
    fs = done.get("free-space", {})
    fkm: dict[int, Path] = {}
    failed: list[BaseException] = []
    fitter = None
    if "closed-loop" in todo:
        # needs only the free-space runs: fitted beside the second stage, not after it
        say("fitting the forward models (MLP) for the closed loop", None)

        def fit() -> None:
            try:
                fkm.update(_fit_fkms(rig, fs, calibration, out / "fkm",
                                     min(o.repeats, o.closed_loop_repeats)))
            except BaseException as exc:  # raised again below, in the suite's thread
                failed.append(exc)

        fitter = threading.Thread(target=fit, name="fkm-fit")
        fitter.start()
    second = {}
    if "transfer" in todo:
        second["transfer"] = transfer_sessions(o, fs)
    for exp in ("constant-load", "variable-load"):
        if exp in todo:
            second[exp] = load_sessions(o, fs, experiment_key(exp))
    try:
        stage(second)
    finally:
        if fitter is not None:
            fitter.join()
    if failed:
        raise failed[0]
    if fitter is not None:
        learned = {"free_space": fs, "constant_load": done.get("constant-load", {}),
                   "variable_load": done.get("variable-load", {})}
        stage({"closed-loop": closed_loop_sessions(o, learned, fkm)})
    return done, walls


def run_suite(names: list[str], out: Path, o: SuiteOptions | None = None,
              rig_path: str | None = None,
              progress: Callable[[str, SessionResult | None], None] | None = None,
              keep_sessions: bool = False) -> dict[str, Any]:
    """Run the named experiments (with what they need) into ``out``; the results dict (also
    written to ``out/results.json``). ``keep_sessions``: the sessions themselves are returned
    under ``"_sessions"`` too (experiment -> key -> :class:`SessionResult`), not written."""
    o = o or SuiteOptions()
    rig = load_rig(rig_path)
    todo = resolve_names(names)
    t0 = time.monotonic()
    out.mkdir(parents=True, exist_ok=True)
    say = progress or (lambda text, res: None)
    calibration = out / "calibration.json"
    # the controller host imports torch and the controller while the calibration runs (on one
    # core); every session's ``tdcr run`` is then forked from it
    host = ControllerHost(session_env())
    host_start = threading.Thread(target=host.try_start, name="controller-host-start")
    host_start.start()
    try:
        if not calibration.exists():
            say("calibrating the simulated rig (zeroing, registration)", None)
            calibrate_once(rig, calibration, rig_path)
        host_start.join()
        if not host.running:
            say(f"no controller host ({host.error}): a new interpreter per session", None)
        done, walls = _run_stages(todo, o, rig, calibration, out, rig_path, say, host)
    finally:
        host_start.join()
        host.close()
    results = collect_results(done, o, rig.learning.threshold_pct)
    failed = {name: {k: r.error or r.summary["stop"]["text"] for k, r in group.items()
                     if not r.ok or r.summary["stop"]["reason"] != "RUN_COMPLETE"}
              for name, group in done.items()}
    results["failed_sessions"] = {k: v for k, v in failed.items() if v}
    untrue = {name: {k: r.truth_error for k, r in group.items() if r.ok and r.truth is None}
              for name, group in done.items()}
    results["truth_not_joined"] = {k: v for k, v in untrue.items() if v}
    results["experiments"] = todo
    results["options"] = {k: getattr(o, k) for k in o.__dataclass_fields__}
    results["stage_wall_s"] = walls
    results["session_wall_s"] = {name: float(sum(r.wall_s for r in group.values()))
                                 for name, group in done.items()}
    results["wall_s"] = time.monotonic() - t0
    atomic_write_json(out / "results.json", results)
    if keep_sessions:
        results["_sessions"] = done
    return results
