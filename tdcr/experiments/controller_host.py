"""A process that has imported the controller once and forks a ``tdcr run`` per session.

A fresh ``python -m tdcr.cli run`` spends ~2.5 s of CPU importing torch and the
controller, and ~0.8 s tearing the interpreter down again; the suite runs dozens of them on
two cores. :class:`ControllerHost` starts ``python -m tdcr.experiments.controller_host``
once: it imports those modules (and loads the learner's numba kernels) and then, per
request, forks a child that runs
``tdcr.cli.main(argv)`` with stdout and stderr on the session's console file, exactly
as the subprocess would (its own process, its own learner, the same transports), and exits
with ``os._exit`` after flushing. The host itself stays single-threaded, so each fork is of a
process with no other thread. A child whose host imported a source file that has changed
since executes a new ``python -m tdcr.cli`` instead (same pid, same output file).

Protocol on the host's stdin / stdout, one line each: ``RUN <id> <json>`` (``argv``,
``console``, ``cwd``) -> ``STARTED <id> <pid>``, later ``EXIT <id> <code>`` (a signal N is
``-N``, as in :mod:`subprocess`); ``READY`` once the imports are done. End of stdin: the
host stops its children (SIGTERM, then SIGKILL) and exits.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

__all__ = ["ControllerHost", "ControllerHostError", "main", "run_cli", "session_env"]

ROOT = Path(__file__).resolve().parents[2]
#: what ``tdcr run`` imports on its way to the loop (``tdcr.run.run``'s local imports)
#: (not torch._dynamo: the de novo pretraining no longer imports it, calibration.train.PlainAdam)
PRELOAD = ("torch", "numpy", "torch.optim",
           "tdcr.cli", "tdcr.run", "controller.loop.control_loop",
           "controller.learning.learner", "controller.learning.online_training",
           "controller.records.run_log",
           "controller.loop.tip_filter", "controller.models.weights", "controller.models",
           "controller.loop.feedback", "controller.models.fkm_file", "calibration.train",
           "calibration.calibrate", "calibration.preflight", "calibration.result",
           "calibration.rig_io", "firmware_bridge.can_log", "firmware_bridge.epos4",
           "firmware_bridge.ndi.client", "firmware_bridge.transport", "rich.console",
           "rich.table")
STOP_GRACE_S = 5.0  # SIGTERM -> SIGKILL for children left when the host stops


def session_env() -> dict[str, str]:
    """The environment of a session's processes (and of the host they are forked from): the
    project importable, torch on one thread."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


def run_cli(argv: Sequence[str], console: Path, host: ControllerHost | None = None,
            timeout_s: float | None = None) -> int:
    """``python -m tdcr.cli ARGV`` with its output in ``console`` (the command line its
    first line): forked from ``host`` when given, else a new interpreter; its exit code
    (:class:`subprocess.TimeoutExpired` past ``timeout_s``)."""
    cmd = [sys.executable, "-m", "tdcr.cli", *argv]
    console.write_text(" ".join(cmd) + ("  (forked from the controller host)" if host else "")
                       + "\n")
    if host is not None:
        return host.run(argv, console, ROOT, timeout_s)
    with open(console, "a") as out:
        return subprocess.run(cmd, cwd=ROOT, env=session_env(), stdout=out,
                              stderr=subprocess.STDOUT, timeout=timeout_s,
                              check=False).returncode


class ControllerHostError(RuntimeError):
    """The host did not start, died, or refused a request (the message says which)."""


# ---------------------------------------------------------------------------- the host process


def _stale_modules(since: float, root: Path = ROOT) -> list[str]:
    """The imported source files under ``root`` (not its .venv) modified after ``since``
    (time.time())."""
    stale = []
    for mod in list(sys.modules.values()):
        path = getattr(mod, "__file__", None)
        if not path or not path.startswith(str(root)) or "/.venv/" in path:
            continue
        try:
            if os.stat(path).st_mtime > since:
                stale.append(path)
        except OSError:
            stale.append(path)
    return stale


def _child(argv: list[str], console: str, cwd: str, loaded_at: float) -> None:
    """In the forked child: become ``python -m tdcr.cli ARGV > console 2>&1``; never
    returns. If the project's code changed since the host imported it (``loaded_at``), the
    child executes a new interpreter instead, so a session never runs stale code."""
    code = 1
    try:
        fd = os.open(console, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        os.close(null)
        sys.stdin = open(0, closefd=False)  # fds 0-2 stay open for the life of the process
        sys.stdout = open(1, "w", closefd=False)
        sys.stderr = open(2, "w", buffering=1, closefd=False)
        os.chdir(cwd)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        signal.set_wakeup_fd(-1)
        import random

        import numpy as np

        random.seed()  # a fresh interpreter's unseeded generators, not copies of the host's
        np.random.seed()  # noqa: NPY002 - the legacy global generator is what is reseeded
        if _stale_modules(loaded_at):  # the code changed on disk since the host imported it
            os.execv(sys.executable, [sys.executable, "-m", "tdcr.cli", *argv])
        sys.argv = [str(ROOT / "tdcr" / "cli.py"), *argv]
        from tdcr.cli import main as cli_main

        code = cli_main(argv)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:  # as an uncaught exception in a fresh interpreter: traceback, 1
        import traceback

        traceback.print_exc()
        code = 1
    finally:
        import logging

        with contextlib.suppress(BaseException):
            logging.shutdown()
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code if isinstance(code, int) and 0 <= code < 256 else 1)


def _serve() -> int:
    """The host's loop: requests on stdin, children reaped on SIGCHLD; single-threaded."""
    import importlib

    loaded_at = time.time()
    for name in PRELOAD:
        importlib.import_module(name)
    from controller.learning.ccminn_fit import warm_up

    warm_up()  # the learner's numba kernels, loaded once here instead of in every learner
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is for the children (they stop)
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)  # only to wake the select up
    out = sys.stdout
    children: dict[int, str] = {}  # pid -> request id

    def say(line: str) -> None:
        out.write(line + "\n")
        out.flush()

    def reap() -> None:
        while children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            rid = children.pop(pid, None)
            if rid is not None:
                say(f"EXIT {rid} {os.waitstatus_to_exitcode(status)}")

    say("READY")
    stdin = sys.stdin.buffer
    pending = b""
    try:
        while True:
            ready, _, _ = select.select([stdin, wake_r], [], [])
            if wake_r in ready:
                with contextlib.suppress(BlockingIOError):
                    os.read(wake_r, 512)
                reap()
            if stdin not in ready:
                continue
            chunk = os.read(stdin.fileno(), 65536)
            if not chunk:
                return 0
            pending += chunk
            while b"\n" in pending:
                line, pending = pending.split(b"\n", 1)
                words = line.decode().split(" ", 2)
                if len(words) != 3 or words[0] != "RUN":
                    say(f"ERROR {line.decode()[:80]!r}: expected RUN <id> <json>")
                    continue
                req = json.loads(words[2])
                pid = os.fork()
                if pid == 0:
                    _child(list(req["argv"]), str(req["console"]), str(req["cwd"]),
                           loaded_at)
                children[pid] = words[1]
                say(f"STARTED {words[1]} {pid}")
            reap()
    finally:
        _stop_children(children)


def _stop_children(children: dict[int, str]) -> None:
    for pid in children:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGTERM)
    end = time.monotonic() + STOP_GRACE_S
    while children and time.monotonic() < end:
        for pid in list(children):
            with contextlib.suppress(ChildProcessError):
                if os.waitpid(pid, os.WNOHANG)[0] == pid:
                    children.pop(pid)
        time.sleep(0.05)
    for pid in children:
        with contextlib.suppress(ProcessLookupError, ChildProcessError):
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m tdcr.experiments.controller_host`` (no arguments)."""
    if argv:
        print(f"controller_host: takes no arguments, got {list(argv)}", file=sys.stderr)
        return 2
    return _serve()


# ---------------------------------------------------------------------------- the suite's end


class ControllerHost:
    """The suite's handle on a host process; ``run`` may be called from several threads.

    ``env``: the host's (and so every child's) environment, used as given; None:
    :func:`session_env`.
    """

    def __init__(self, env: dict[str, str] | None = None, ready_timeout_s: float = 120.0
                 ) -> None:
        self.env = env
        self.ready_timeout_s = ready_timeout_s
        self._proc: subprocess.Popen[str] | None = None
        self._lock = threading.Lock()
        self._waiting: dict[str, queue.Queue[tuple[str, int]]] = {}
        self._next = 0
        self._reader: threading.Thread | None = None
        self.error = ""  # why try_start failed

    @property
    def running(self) -> bool:
        """True while the host process runs and takes requests."""
        return self._proc is not None and self._proc.poll() is None

    def try_start(self) -> bool:
        """:meth:`start`, its failure kept in ``error`` instead of raised; True if started."""
        try:
            self.start()
        except (ControllerHostError, OSError) as exc:
            self.error = str(exc)
            return False
        return True

    def start(self) -> ControllerHost:
        """Start the host and wait until it has imported the controller."""
        env = self.env if self.env is not None else session_env()
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "tdcr.experiments.controller_host"], cwd=ROOT, env=env,
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1)
        assert self._proc.stdout is not None
        ready, _, _ = select.select([self._proc.stdout], [], [], self.ready_timeout_s)
        line = self._proc.stdout.readline() if ready else ""
        if line.strip() != "READY":
            self.close()
            raise ControllerHostError(f"the controller host did not start (said {line!r})")
        self._reader = threading.Thread(target=self._read, name="controller-host-reader",
                                        daemon=True)
        self._reader.start()
        return self

    def _read(self) -> None:
        assert self._proc is not None and self._proc.stdout is not None
        for line in self._proc.stdout:
            words = line.split()
            if len(words) == 3 and words[0] in ("STARTED", "EXIT"):
                with self._lock:
                    q = self._waiting.get(words[1])
                if q is not None:
                    q.put((words[0], int(words[2])))
        with self._lock:  # the host is gone: nobody waits forever
            for q in self._waiting.values():
                q.put(("GONE", 0))

    def run(self, argv: Sequence[str], console: Path, cwd: Path = ROOT,
            timeout_s: float | None = None) -> int:
        """Run ``tdcr.cli.main(argv)`` in a forked child, output appended to
        ``console``; its exit code (``-N``: killed by signal N). On timeout the child is
        killed and :class:`subprocess.TimeoutExpired` raised."""
        if self._proc is None or self._proc.poll() is not None or self._proc.stdin is None:
            raise ControllerHostError("the controller host is not running")
        q: queue.Queue[tuple[str, int]] = queue.Queue()
        with self._lock:
            self._next += 1
            rid = str(self._next)
            self._waiting[rid] = q
            req = json.dumps({"argv": list(argv), "console": str(console), "cwd": str(cwd)})
            self._proc.stdin.write(f"RUN {rid} {req}\n")
            self._proc.stdin.flush()
        try:
            kind, pid = q.get(timeout=30.0)
            if kind != "STARTED":
                raise ControllerHostError("the controller host exited before it forked")
            end = None if timeout_s is None else time.monotonic() + timeout_s
            while True:
                left = None if end is None else end - time.monotonic()
                try:
                    kind, code = q.get(timeout=None if left is None else max(left, 0.0))
                except queue.Empty:
                    _kill(pid)
                    q.get(timeout=STOP_GRACE_S + 5.0)
                    raise subprocess.TimeoutExpired(list(argv), timeout_s or 0.0) from None
                if kind == "GONE":
                    raise ControllerHostError(f"the controller host exited while {pid} ran")
                return code
        finally:
            with self._lock:
                self._waiting.pop(rid, None)

    def close(self) -> None:
        """Stop the host (it stops children still running); idempotent."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        if proc.stdin is not None:
            with contextlib.suppress(OSError):
                proc.stdin.close()
        try:
            proc.wait(timeout=STOP_GRACE_S + 5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5.0)
        if self._reader is not None:
            self._reader.join(5.0)
        if proc.stdout is not None:
            proc.stdout.close()

    def __enter__(self) -> ControllerHost:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def _kill(pid: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGTERM)
    end = time.monotonic() + STOP_GRACE_S
    while time.monotonic() < end:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGKILL)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
