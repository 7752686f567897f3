"""A simulator service (``python -m MODULE ARGS``) in its own process, for tests and demos.

The service prints one ready line (``PREFIX ...``) on stdout once it serves; the context manager
waits for it, and on exit sends SIGTERM, waits, then SIGKILL, so nothing is left behind.
"""

from __future__ import annotations

import contextlib
import os
import select
import subprocess
import sys
from pathlib import Path

__all__ = ["ChildService"]

ROOT = Path(__file__).resolve().parents[1]


class ChildService:
    """``python -m module *args`` until exit; ``ready_line`` is its first stdout line."""

    def __init__(self, module: str, args: tuple[str, ...], ready_prefix: str,
                 ready_timeout_s: float = 60.0) -> None:
        self.args = [sys.executable, "-m", module, *args]
        self.ready_prefix = ready_prefix
        self.ready_timeout_s = ready_timeout_s
        self.ready_line = ""
        self.proc: subprocess.Popen[str] | None = None
        self.stderr_text = ""
        self.stdin_pipe = False  # set before start() to talk to the service on its stdin

    def start(self) -> str:
        """Start the process and return its ready line (RuntimeError if it does not come)."""
        env = dict(os.environ)
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        self.proc = subprocess.Popen(self.args, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     stdin=subprocess.PIPE if self.stdin_pipe else None,
                                     text=True, cwd=ROOT, env=env, bufsize=1)
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], self.ready_timeout_s)
        line = self.proc.stdout.readline() if ready else ""
        if not line.startswith(self.ready_prefix):
            self.stop()
            raise RuntimeError(f"{' '.join(self.args[2:4])} did not start (got {line!r}): "
                               f"{self.stderr_text}")
        self.ready_line = line.strip()
        return self.ready_line

    def request(self, line: str, timeout_s: float = 10.0) -> str:
        """Write one line to the service's stdin and return its next stdout line."""
        if self.proc is None or self.proc.stdin is None or self.proc.stdout is None:
            raise RuntimeError("the service is not running with a stdin pipe")
        self.proc.stdin.write(line.rstrip("\n") + "\n")
        self.proc.stdin.flush()
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout_s)
        if not ready:
            raise TimeoutError(f"no answer to {line!r} within {timeout_s} s")
        return self.proc.stdout.readline().strip()

    def stop(self) -> None:
        """SIGTERM, wait, SIGKILL; keeps what it wrote on stderr in ``stderr_text``."""
        if self.proc is None:
            return
        if self.proc.stdin is not None:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
            self.proc.stdin = None  # communicate() must not flush it again
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        _, err = self.proc.communicate()
        self.stderr_text = err or ""
        self.proc = None
