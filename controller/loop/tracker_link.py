"""The loop's tracker connection, and its re-opening off the cycle thread when the serial line
goes away (a pulled USB cable, an adapter that re-enumerates) or a Vega's TCP connection does
(a pulled Ethernet cable, a Vega restarted: firmware_bridge/ndi/tcp.py).

The cycle never blocks on it: when a read or write of the tracker's port fails, :meth:`lost`
closes the client and starts a thread that re-opens the port every ``retry_s`` and sets the
tracker up again (``connect``: the full start-up, break, INIT, tool ROMs, tracking). The loop
meanwhile sees no frames (the tip filter goes stale and the loop holds the pose, as when the
marker is hidden); :meth:`take` hands it the new client, and its tools' port handles
(``firmware_bridge.ndi.tools.ToolHandles``: loading the ROMs again may give other handles),
once it is up.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable
from typing import Any

__all__ = ["TrackerLink"]

log = logging.getLogger(__name__)

#: seconds between attempts to re-open the tracker's port
RETRY_S = 0.5


class TrackerLink:
    """Re-opens the tracker after its line failed. ``connect()`` -> (client, the tools' port
    handles, a ``ToolHandles``); None: a lost line is not re-opened (the loop stays without
    frames)."""

    def __init__(self, connect: Callable[[], tuple[Any, Any]] | None,
                 retry_s: float = RETRY_S) -> None:
        if not retry_s > 0:
            raise ValueError(f"retry_s = {retry_s!r}: must be > 0")
        self._connect = connect
        self.retry_s = float(retry_s)
        self.losses = 0  # times the line went away
        self.reconnects = 0  # times it was set up again
        self.last_error = ""
        self._new: tuple[Any, Any] | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def reconnecting(self) -> bool:
        """True while the re-opening thread runs."""
        t = self._thread
        return t is not None and t.is_alive()

    def lost(self, client: Any, exc: BaseException) -> None:
        """The line of ``client`` failed with ``exc`` (cycle thread): close it, and start
        re-opening the port in the background."""
        self.losses += 1
        self.last_error = f"{type(exc).__name__}: {exc}"
        log.error("tracker line lost (%s): holding the pose%s", self.last_error,
                  "; re-opening it" if self._connect is not None else "")
        # the fd is gone or broken: closing it cannot block
        with contextlib.suppress(Exception):
            client.close()
        if self._connect is None or self.reconnecting:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._reopen, name="tracker-reconnect",
                                        daemon=True)
        self._thread.start()

    def take(self) -> tuple[Any, Any] | None:
        """The re-opened (client, tool handles), once, when it is up; else None (cycle thread,
        never blocks)."""
        if self._new is None:
            return None
        with self._lock:
            new, self._new = self._new, None
        return new

    def close(self) -> None:
        """Stop re-opening; close a client that was re-opened but never taken."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        new = self.take()
        if new is not None:
            with contextlib.suppress(Exception):
                new[0].close()

    def _reopen(self) -> None:
        assert self._connect is not None
        tries = 0
        while not self._stop.wait(self.retry_s):
            tries += 1
            try:
                new = self._connect()
            except Exception as exc:  # the port is not back yet, or the tracker not up
                if tries == 1 or tries % 20 == 0:
                    log.warning("tracker not back yet (try %d): %s: %s", tries,
                                type(exc).__name__, exc)
                continue
            if self._stop.is_set():  # the run ended meanwhile
                with contextlib.suppress(Exception):
                    new[0].close()
                return
            with self._lock:
                self._new = new
            self.reconnects += 1
            log.warning("tracker re-opened after %d tries", tries)
            return
