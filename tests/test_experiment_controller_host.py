"""The controller host (``tdcr run`` forked per session) and the suite's scheduling."""

from __future__ import annotations

import os
import subprocess
import threading
from pathlib import Path

import pytest

from tdcr.experiments import suite
from tdcr.experiments.controller_host import ControllerHost, ControllerHostError
from tdcr.experiments.protocol import SuiteOptions
from tdcr.experiments.sessions import Session, SessionResult, expected_loops, session_env

# one worker runs this module: its module fixture is set up once (pytest-xdist, loadgroup)
pytestmark = pytest.mark.xdist_group("experiment_controller_host")


@pytest.fixture(scope="module")
def host():
    with ControllerHost(session_env()) as h:
        yield h


def test_host_runs_the_cli_in_a_child_with_its_exit_code_and_output(host, tmp_path):
    ok = tmp_path / "ok.log"
    assert host.run(["check-rig", "controller/rigs/default.toml"], ok) == 0
    assert "rig 'tdcr-default' is valid" in ok.read_text()
    bad = tmp_path / "bad.log"
    bad.write_text("the command line\n")
    assert host.run(["run", "--no-such-option"], bad) == 2  # argparse's exit status
    text = bad.read_text()
    assert text.startswith("the command line\n")  # appended to, as the session writes it first
    assert "unrecognized arguments: --no-such-option" in text
    # the child exited, the host did not: it takes the next request
    assert host.running and host.run(["check-rig", "/nonexistent.toml"], bad) == 2
    assert "does not exist" in bad.read_text()


def test_host_serves_several_threads_at_once(host, tmp_path):
    codes: dict[int, int] = {}

    def one(i: int) -> None:
        codes[i] = host.run(["check-rig", "controller/rigs/default.toml"],
                            tmp_path / f"c{i}.log")

    threads = [threading.Thread(target=one, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert codes == {0: 0, 1: 0, 2: 0, 3: 0}
    assert all("is valid" in (tmp_path / f"c{i}.log").read_text() for i in range(4))


def test_host_kills_a_child_past_its_timeout(host, tmp_path):
    """A ``tdcr sim`` runs until it is stopped: the timeout ends it, the host stays."""
    log = tmp_path / "sim.log"
    with pytest.raises(subprocess.TimeoutExpired):
        host.run(["sim", "--lockstep"], log, timeout_s=4.0)
    assert host.running
    assert host.run(["check-rig", "controller/rigs/default.toml"], tmp_path / "after.log") == 0


def test_closed_host_refuses_requests_and_leaves_no_process(tmp_path):
    h = ControllerHost(session_env()).start()
    pid = h._proc.pid
    h.close()
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
    with pytest.raises(ControllerHostError, match="not running"):
        h.run(["check-rig", "controller/rigs/default.toml"], tmp_path / "x.log")


def test_a_changed_source_file_makes_the_host_stale(tmp_path, monkeypatch):
    import sys
    import time
    import types

    from tdcr.experiments.controller_host import _stale_modules

    src = tmp_path / "mod.py"
    src.write_text("x = 1\n")
    fake = types.ModuleType("fake_project_module")
    fake.__file__ = str(src)
    monkeypatch.setitem(sys.modules, "fake_project_module", fake)
    t = time.time()
    os.utime(src, (t - 10.0, t - 10.0))
    assert _stale_modules(t - 5.0, tmp_path) == []
    os.utime(src, (t, t))  # edited after the host imported it
    assert _stale_modules(t - 5.0, tmp_path) == [str(src)]


def test_sessions_start_longest_first(tmp_path, monkeypatch):
    from tdcr.experiments import sessions as mod

    started: list[str] = []
    monkeypatch.setattr(mod, "run_session", lambda s, c, out, rig_path=None, host=None: (
        started.append(s.key), SessionResult(s, out, summary={}))[1])
    given = [Session("transfer", "transfer", "circle", loops=1, learning=False),
             Session("fnn", "free-space", "circle", model="fnn", loops=3),
             Session("ccminn", "free-space", "circle", loops=10),
             Session("closed", "closed-loop", "circle", loops=2, learning=False,
                     stop_after_application=0)]
    res = mod.run_sessions(given, tmp_path / "c.json", tmp_path, jobs=1)
    assert started == ["ccminn", "fnn", "closed", "transfer"]
    assert list(res) == [f"{s.experiment}/{s.key}" for s in given]  # results in given order
    assert [expected_loops(s) for s in given] == [1, 3, 5, 2]


def test_forward_models_are_fitted_beside_the_second_stage(tmp_path, monkeypatch):
    """The closed loop's forward models need only the free-space runs: their fit runs while
    the transfer and load sessions do, and its failure is not lost."""
    fit_running = threading.Event()
    seen: dict[str, bool] = {}

    def fake_sessions(flat, calibration, root, jobs, rig_path, on_done=None, host=None):
        exp = flat[0].experiment
        if exp in ("transfer", "constant-load"):
            seen["fit_during_second_stage"] = fit_running.wait(30.0)
        out = {}
        for s in flat:
            d = root / s.experiment / s.key
            d.mkdir(parents=True, exist_ok=True)
            (d / "weights_final.safetensors").write_bytes(b"w")
            out[f"{s.experiment}/{s.key}"] = SessionResult(s, d, summary={"loops": []})
        return out

    def fake_fit(rig, fs, calibration, out, repeats):
        fit_running.set()
        return {0: Path(out) / "fkm-r0.safetensors"}

    monkeypatch.setattr(suite, "run_sessions", fake_sessions)
    monkeypatch.setattr(suite, "_fit_fkms", fake_fit)
    o = SuiteOptions(repeats=1, trajectories=("circle",))
    done, _ = suite._run_stages(["free-space", "transfer", "constant-load", "variable-load",
                                 "closed-loop"], o, None, tmp_path / "c.json", tmp_path,
                                None, lambda *a: None, ControllerHost())
    assert seen == {"fit_during_second_stage": True}
    assert {s.condition for s in (r.session for r in done["closed-loop"].values())} == {
        "free_space", "constant_load", "variable_load"}

    def broken_fit(*a):
        raise ValueError("no usable ticks")

    monkeypatch.setattr(suite, "_fit_fkms", broken_fit)
    fit_running.set()
    with pytest.raises(ValueError, match="no usable ticks"):
        suite._run_stages(["free-space", "closed-loop"], o, None, tmp_path / "c.json",
                          tmp_path / "b", None, lambda *a: None, ControllerHost())
