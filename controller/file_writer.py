"""A record file written by its own thread from a ring the loop fills (run log, CAN log).

The file is created exclusively (one per run). The writer thread drains the ring every
``write_interval_s`` and fsyncs at least every ``fsync_interval_s``, so a crash loses at most
the last second; :meth:`BackgroundFileWriter.close` drains everything, fsyncs and closes. A
failure of the writer (disk full, ...) never reaches the loop: it is kept in ``error`` and
raised by ``close``.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

__all__ = ["BackgroundFileWriter"]


class BackgroundFileWriter:
    """Base of a ring-fed record file. Subclasses set ``what`` (the file's name in messages)
    and ``error_type``, call :meth:`_open` then :meth:`_start`, and implement ``_drain``."""

    what = "file"
    error_type: type[Exception] = RuntimeError

    def _open(self, path: str | Path, capacity: int, write_interval_s: float,
              fsync_interval_s: float, header: bytes = b"") -> None:
        """Check the settings and create the file (refused when it exists); ``header`` is
        written and fsynced at once, before anything else is set up."""
        err = self.error_type
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise err(f"capacity = {capacity!r}: expected a whole number >= 1")
        if not (0 < write_interval_s <= fsync_interval_s <= 1.0):
            raise err(f"need 0 < write_interval_s ({write_interval_s}) <= "
                      f"fsync_interval_s ({fsync_interval_s}) <= 1 s")
        self.path = Path(path)
        try:
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            raise err(f"{self.what} {self.path} already exists") from None
        except OSError as exc:
            raise err(f"cannot create {self.what} {self.path}: {exc}") from None
        if header:
            self._write_all(header)
            os.fsync(self._fd)
        self.capacity = capacity
        self.write_interval_s = float(write_interval_s)
        self.fsync_interval_s = float(fsync_interval_s)
        self.fsyncs = 0
        self.error: BaseException | None = None  # the writer's failure, if any
        self._closed = False
        self._stop = threading.Event()
        self._wake = threading.Event()

    def _start(self, thread_name: str) -> None:
        self._thread = threading.Thread(target=self._run, name=thread_name, daemon=True)
        self._thread.start()

    def _write_all(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]

    def _drain(self, final: bool = False) -> None:
        """Write what the ring holds (``final``: everything, the file is closing)."""
        raise NotImplementedError

    def _run(self) -> None:
        last_sync = time.monotonic()
        try:
            while not self._stop.is_set():
                self._wake.wait(self.write_interval_s)
                self._wake.clear()
                self._drain()
                now = time.monotonic()
                if now - last_sync >= self.fsync_interval_s - 1e-3:
                    os.fsync(self._fd)
                    self.fsyncs += 1
                    last_sync = now
            self._drain(final=True)
            os.fsync(self._fd)
            self.fsyncs += 1
        except BaseException as exc:  # disk full, closed fd...: keep the loop running
            self.error = exc

    def close(self) -> None:
        """Drain everything, fsync and close the file; raises ``error_type`` if writing
        failed."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._wake.set()
        self._thread.join()
        os.close(self._fd)
        if self.error is not None:
            raise self.error_type(f"{self.what} {self.path}: writing failed: "
                                  f"{self.error}") from self.error

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
