"""The learner watched from outside the control cycle: dead or hung, it is restarted, within a
budget.

A thread of the run (never the cycle thread: a restart spawns a process, which takes tens of ms
to seconds) looks at the learner every ``period_s``:

* **dead**: the process exited (a crash, the OOM killer, ``kill``);
* **hung**: it runs but its loop has not gone round for ``hung_s`` (its heartbeat, written
  every poll; an update stops it for ~0.1-1 s, so ``hung_s`` is several times that): stopped
  by SIGSTOP, a deadlock, swapped out. It is killed first.

Either way it is restarted from the last good weights (``LearnerHandle.restart``: the
counters carry on, the pool it had not finished is retried once). After ``max_restarts``
restarts learning is switched off for the rest of the run: ``disabled_reason`` says why, the
loop goes on in application mode with the weights it has and the summary and live view say
so. Every event is kept in :attr:`events` (time, kind, detail) for the summary.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

__all__ = ["LearnerSupervisor", "SupervisorEvent"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SupervisorEvent:
    """One thing the supervisor saw or did: ``t_s`` (monotonic s since it started), ``kind``
    (``died`` | ``hung`` | ``restarted`` | ``restart failed`` | ``learning off``), ``detail``."""

    t_s: float
    kind: str
    detail: str

    def to_dict(self) -> dict[str, Any]:
        return {"t_s": round(self.t_s, 3), "kind": self.kind, "detail": self.detail}


class LearnerSupervisor:
    """Watch ``handle`` (a started ``LearnerHandle``) in a daemon thread: :meth:`start`,
    :meth:`stop`. ``hung_s``: heartbeat age (s) that counts as hung; ``max_restarts``: restarts
    allowed before learning is switched off (0: never restart)."""

    def __init__(self, handle: Any, *, hung_s: float = 10.0, max_restarts: int = 3,
                 period_s: float = 0.25) -> None:
        if not hung_s > 0:
            raise ValueError(f"hung_s = {hung_s!r} must be > 0")
        if max_restarts < 0:
            raise ValueError(f"max_restarts = {max_restarts!r} must be >= 0")
        if not 0 < period_s <= hung_s:
            raise ValueError(f"period_s = {period_s!r} must be in (0, hung_s]")
        self.handle = handle
        self.hung_s = float(hung_s)
        self.max_restarts = int(max_restarts)
        self.period_s = float(period_s)
        self.restarts = 0
        self.disabled_reason = ""  # set once learning is switched off
        self.events: list[SupervisorEvent] = []
        self._t0 = time.monotonic()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._watch, name="learner-supervisor",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30.0)
            self._thread = None

    def _event(self, kind: str, detail: str) -> None:
        self.events.append(SupervisorEvent(time.monotonic() - self._t0, kind, detail))

    def check(self) -> None:
        """One look at the learner (what the thread does every ``period_s``)."""
        if self.disabled_reason:
            return
        h = self.handle
        if not h.is_alive():
            what = "died"
            detail = f"the learner exited (exit code {h.last_exitcode})"
        elif not h.ready:  # starting: importing torch and building its trainer takes seconds
            waited = time.monotonic() - h.started_s
            if waited <= h.options.ready_timeout_s:
                return
            what = "hung"
            detail = f"the learner did not get ready in {waited:.0f} s: killed"
        elif h.heartbeat_age_s() > self.hung_s:
            what = "hung"
            detail = (f"the learner's heartbeat is {h.heartbeat_age_s():.1f} s old (over "
                      f"{self.hung_s:g} s): killed")
        else:
            return
        log.error("%s", detail)
        self._event(what, detail)
        if self.restarts >= self.max_restarts:
            self.disabled_reason = (f"learning off: the learner {what} after {self.restarts} "
                                    f"restart(s) (learning.max_learner_restarts = "
                                    f"{self.max_restarts})")
            log.error("%s; the run goes on in application mode", self.disabled_reason)
            self._event("learning off", self.disabled_reason)
            try:
                h.stop()
            except Exception as exc:  # the process may be gone already
                log.debug("stopping the learner: %s", exc)
            return
        self.restarts += 1
        try:
            h.restart(wait=False, stop_timeout_s=0.5 if what == "hung" else 5.0)
        except Exception as exc:  # counted against the budget; tried again next look
            log.error("learner restart failed: %s: %s", type(exc).__name__, exc)
            self._event("restart failed", f"{type(exc).__name__}: {exc}")
            return
        log.warning("learner restarted (%d of at most %d) from the last good weights",
                    self.restarts, self.max_restarts)
        self._event("restarted", f"restart {self.restarts} of {self.max_restarts}")

    def _watch(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                self.check()
            except Exception as exc:  # the supervisor must not die silently
                log.exception("learner supervisor: %s", exc)

    def summary(self) -> dict[str, Any]:
        """What the summary records: restarts, whether learning was switched off, events."""
        return {"restarts": self.restarts, "learning_off": self.disabled_reason,
                "hung_s": self.hung_s, "max_restarts": self.max_restarts,
                "events": [e.to_dict() for e in self.events]}
