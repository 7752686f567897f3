"""A record file written by its own thread from a ring the loop fills (run log, CAN log, the
simulator's truth log).

The file is created exclusively (one per run). The writer thread drains the ring every
``write_interval_s`` and fsyncs at least every ``fsync_interval_s``, so a crash loses at most
the last second; :meth:`BackgroundFileWriter.close` drains everything, fsyncs and closes. A
failure of the writer (disk full, ...) never reaches the loop: it is kept in ``error`` and
raised by ``close``.
"""

from __future__ import annotations

import math
import os
import threading
import time
from pathlib import Path

import numpy as np

__all__ = ["BackgroundFileWriter", "CsvRingWriter"]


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


class CsvRingWriter(BackgroundFileWriter):
    """A CSV file of float rows fed through a preallocated single-producer ring.

    :meth:`put` copies one row into the ring and returns at once (no allocation, no lock);
    when the ring is full the row is dropped and counted (``dropped``). The writer thread
    formats whole rows with ``row_format`` (override :meth:`_format` for a column that is not
    a number) and appends them, so the file only ever holds complete rows.
    """

    def _open_csv(self, path: str | Path, columns: tuple[str, ...], row_format: str,
                  capacity: int, write_interval_s: float, fsync_interval_s: float) -> None:
        self._open(path, capacity, write_interval_s, fsync_interval_s,
                   header=(",".join(columns) + "\n").encode())
        self.ncols = len(columns)
        self.row_format = row_format
        self._ring = np.full((capacity, self.ncols), math.nan)
        self._slots = [self._ring[i] for i in range(capacity)]  # row views, made once
        self._head = 0  # rows put (written by the producer only)
        self._tail = 0  # rows drained (written by the writer thread only)
        self.dropped = 0  # rows refused because the ring was full
        self.written = 0  # rows in the file (os.write done)

    def put(self, row: np.ndarray) -> bool:
        """Copy one (ncols,) row into the ring; False when dropped (ring full, counted).
        Never blocks, never allocates."""
        if self._closed:
            raise self.error_type(f"{self.what} {self.path} is closed")
        head = self._head
        if head - self._tail >= self.capacity:
            self.dropped += 1
            return False
        np.copyto(self._slots[head % self.capacity], row)
        self._head = head + 1  # publish after the copy (the writer reads up to _head)
        return True

    @property
    def pending(self) -> int:
        """Rows in the ring not yet written."""
        return self._head - self._tail

    def _format(self, vals: list[float]) -> str:
        """One row's line (the writer thread)."""
        return self.row_format % tuple(vals)

    def _drain(self, final: bool = False) -> None:
        head = self._head
        tail = self._tail
        if head == tail:
            return
        cap = self.capacity
        i, j = tail % cap, head % cap
        if i < j:
            block = self._ring[i:j].copy()
        else:
            block = np.concatenate([self._ring[i:], self._ring[:j]])
        self._tail = head  # the slots are free again once copied
        lines = [self._format(vals) for vals in block.tolist()]
        self._write_all("".join(lines).encode())
        self.written += len(lines)
