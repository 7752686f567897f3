"""The learner process and its handle in the controller (Duan et al. 2025, sec. 2.3, Fig. 5).

Processes and channels (all shared memory, created and owned by the handle):

* **inbox** (controller -> learner): a
  :class:`~controller.learning.weight_share.SharedVector` holding the latest data cache pool,
  rows ``[x, y, l1, l2, l3, l4, xt, yt]`` (tip in frame B, cable lengths, the target in force,
  mm) as float32. ``submit``
  copies the pool into a preallocated staging array and publishes it with the seqlock: a few
  microseconds, no lock, no pickling, no thread, so the loop may call it between two ticks.
  Latest wins: a pool the learner had not picked up yet when the next one came is dropped
  (counted as ``pools_superseded``); the pool is the current mapping, an older one is worth
  less than the newest.
* **weights** (learner -> controller): another SharedVector; each validated candidate is
  published with a version (monotonic over the segment's life, also across learner restarts).
  ``poll_new_weights(into)`` copies a new intact version into the live model's flat buffer.
* **status / control**: two small ``multiprocessing`` raw double arrays (no lock): the learner's
  counters and heartbeat; the handle's stop and accumulator-reset requests and the
  calibration's zero (``set_zero_mm``).

The learner is forked when the controller has no other thread yet (the first start, before the bus
is opened: a fork starts in tens of ms, a spawned interpreter importing torch takes ~2.5 s of CPU),
else spawned (a restart while the loop runs: forking a process whose other threads may hold locks
can deadlock the child). It runs torch with one thread, polls the inbox every ``poll_interval_s``,
trains each new pool with :class:`~controller.learning.online_training.Trainer` (FTRL, validation)
and publishes accepted candidates. If it dies, ``is_alive()`` says so and ``restart()`` starts a new
one from the last good weights: the last version the handle adopted, or the initial weights; the
counters carry on and an unfinished pool is retried once. Who decides to restart it is
``controller.learning.supervisor``, a thread of the run, never the control cycle.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing as mp
import os
import signal
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller.learning.online_training import TrainerSpec
from controller.learning.weight_share import SharedVector

__all__ = [
    "LEARNER_NICE",
    "POOL_COLUMNS",
    "PROCESS_NAME",
    "STATUS_FIELDS",
    "LearnerError",
    "LearnerHandle",
    "LearnerOptions",
    "set_process_name",
]

PROCESS_NAME = "tdcr-learner"  # the learner process's name in ps / top / pgrep
POOL_COLUMNS = 8  # x, y, l1..l4, the target's x, y
STATUS_FIELDS = (
    "heartbeat", "ready", "pid", "pools_received", "pools_superseded", "bad_pools", "updates",
    "published", "rejected", "rejected_nonfinite", "rejected_limits", "rejected_loss",
    "last_loss_before", "last_loss_after", "last_update_ms", "last_version",
    "accum_saturated", "accum_resets", "errors",
)
_S = {name: i for i, name in enumerate(STATUS_FIELDS)}
#: the status fields that count: a restarted learner's carry on from its predecessor's
_COUNTERS = ("pools_received", "pools_superseded", "bad_pools", "updates", "published",
             "rejected", "rejected_nonfinite", "rejected_limits", "rejected_loss",
             "accum_resets", "errors")
_C_STOP, _C_RESET, _C_ZERO_VERSION = 0, 1, 2
_C_ZERO = slice(3, 7)  # the calibration's zero (4 module positions, mm), see set_zero_mm
_C_LEN = 7
#: niceness of the learner process: its updates (~150 ms of CPU each) yield to the control loop,
#: the drives (or the emulated rig) and the bus server on a 2-core machine
LEARNER_NICE = 10


class LearnerError(RuntimeError):
    """The learner process could not be started or did not get ready."""


@dataclass(frozen=True)
class LearnerOptions:
    """Process settings: inbox poll period (s), pool capacity (pairs), start timeout (s)."""

    pool_capacity: int = 100
    poll_interval_s: float = 0.002
    ready_timeout_s: float = 60.0

    def __post_init__(self) -> None:
        if self.pool_capacity < 1:
            raise ValueError(f"pool_capacity = {self.pool_capacity} must be >= 1")
        if not 0 < self.poll_interval_s <= 1.0:
            raise ValueError(f"poll_interval_s = {self.poll_interval_s} must be in (0, 1] s")


def set_process_name(name: str) -> bool:
    """Set this process's name as ps, top and pgrep show it (Linux ``PR_SET_NAME``, at most
    15 bytes); a forked learner would otherwise show the controller's name. False where the
    system has no prctl."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(15, name.encode()[:15], 0, 0, 0) == 0  # 15: PR_SET_NAME
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        return False


def _lower_priority() -> None:
    """Run the learner below everything real time: SCHED_OTHER (a learner forked from a thread
    with SCHED_FIFO would inherit it) at niceness :data:`LEARNER_NICE`. Raising one's own
    niceness needs no privilege."""
    if hasattr(os, "sched_setscheduler"):
        try:
            if os.sched_getscheduler(0) != os.SCHED_OTHER:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:  # pragma: no cover - leaving real time is always allowed
            pass
    try:
        os.nice(max(0, LEARNER_NICE - os.nice(0)))
    except OSError:  # pragma: no cover - not Linux
        pass


def _learner_main(spec: TrainerSpec, weights: np.ndarray, weights_name: str, inbox_name: str,
                  poll_s: float, status: Any, control: Any, skip_through: int = 0) -> None:
    """Body of the learner process. Pools of inbox version <= ``skip_through`` are not
    trained (the one a learner died on twice)."""
    # Ctrl-C reaches the whole process group; the controller stops the learner itself
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    set_process_name(PROCESS_NAME)
    _lower_priority()
    parent = os.getppid()
    import torch

    torch.set_num_threads(1)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # pragma: no cover - only settable before any parallel work
        pass
    from controller.learning.online_training import Trainer

    out_sv = SharedVector.attach(weights_name)
    in_sv = SharedVector.attach(inbox_name)
    try:
        writer = out_sv.writer()
        inbox = in_sv.reader()
        buf = np.empty(in_sv.capacity, dtype=np.float32)
        trainer = Trainer(spec, weights)
        resets_seen = control[_C_RESET]
        zero_seen = 0.0
        last_pool_version = skip_through
        status[_S["pid"]] = os.getpid()
        status[_S["ready"]] = 1.0
        while control[_C_STOP] == 0.0 and os.getppid() == parent:  # orphaned: quit
            status[_S["heartbeat"]] = time.monotonic()
            if control[_C_RESET] != resets_seen:
                resets_seen = control[_C_RESET]
                trainer.reset_accumulator()
                status[_S["accum_resets"]] += 1
            if control[_C_ZERO_VERSION] != zero_seen:
                zero_seen = control[_C_ZERO_VERSION]
                trainer.set_zero_mm(tuple(control[_C_ZERO]))
            v = inbox.try_read(buf)
            if v is None or v <= skip_through:
                time.sleep(poll_s)
                continue
            status[_S["pools_received"]] += 1
            if last_pool_version and v > last_pool_version + 1:
                status[_S["pools_superseded"]] += v - last_pool_version - 1
            last_pool_version = v
            n = inbox.length
            pool = buf[:n]
            if n == 0 or n % POOL_COLUMNS or not np.all(np.isfinite(pool)):
                status[_S["bad_pools"]] += 1
                continue
            rows = pool.reshape(-1, POOL_COLUMNS)
            try:
                res = trainer.update(rows[:, :2], rows[:, 2:6], rows[:, 6:8])
            except Exception:  # a bad pool must not crash-loop the learner
                status[_S["errors"]] += 1
                continue
            status[_S["last_loss_before"]] = res.loss_before
            status[_S["last_loss_after"]] = res.loss_after
            status[_S["last_update_ms"]] = res.elapsed_ms
            status[_S["accum_saturated"]] = trainer.ftrl.saturated_fraction()
            if res.accepted:
                status[_S["last_version"]] = writer.publish(trainer.weights)
                status[_S["published"]] += 1
            else:
                status[_S["rejected"]] += 1
                key = ("rejected_nonfinite" if "non-finite" in res.reason else
                       "rejected_limits" if "limits" in res.reason else "rejected_loss")
                status[_S[key]] += 1
            # last: whoever sees the count rise also sees the candidate published or refused
            status[_S["updates"]] += 1
    finally:
        out_sv.close()
        in_sv.close()


def _start_context(spawn: Any) -> Any:
    """The multiprocessing context to start a learner with: fork while this process runs one
    (Python) thread, else ``spawn``. The child sets torch to one thread first, as a forked
    DataLoader worker does; BLAS thread pools re-initialise after a fork themselves."""
    if threading.active_count() == 1 and "fork" in mp.get_all_start_methods():
        return mp.get_context("fork")
    return spawn


class LearnerHandle:
    """The controller's end of the learner: start, feed, adopt, supervise, restart, stop.

    ``initial_weights``: the flat vector the live model starts with (float32, n_params).
    ``submit`` and ``poll_new_weights`` are the calls the loop makes (non-blocking, no
    allocation beyond a few small views); the others belong to the supervising thread.
    """

    def __init__(self, spec: TrainerSpec, initial_weights: np.ndarray,
                 options: LearnerOptions = LearnerOptions()) -> None:
        w = np.asarray(initial_weights)
        if w.ndim != 1 or w.dtype != np.float32 or not np.all(np.isfinite(w)):
            raise ValueError("initial_weights must be a finite 1-D float32 vector, got "
                             f"{w.dtype} {w.shape}")
        self.spec = spec
        self.options = options
        self.n_params = int(w.shape[0])
        self._last_good = w.copy()
        self._ctx = mp.get_context("spawn")
        self._weights_sv = SharedVector.create(self.n_params)
        self._inbox_sv = SharedVector.create(options.pool_capacity * POOL_COLUMNS)
        self._reader = self._weights_sv.reader(exact_length=self.n_params)
        self._inbox = self._inbox_sv.writer()
        self._stage = np.empty((options.pool_capacity, POOL_COLUMNS), dtype=np.float32)
        self._stage_flat = self._stage.reshape(-1)
        self._status = self._ctx.RawArray("d", len(STATUS_FIELDS))
        self._control = self._ctx.RawArray("d", _C_LEN)
        self._proc: Any = None
        self.version = 0  # last adopted weights version (0: the initial weights)
        self.starts = 0
        self.start_method = ""  # of the current learner: "fork" or "spawn" (_start_context)
        self.deaths = 0  # learner exits noticed while it should have been running
        self.last_exitcode: int | None = None
        self._dead_noted = False
        self._carried = dict.fromkeys(_COUNTERS, 0.0)  # counts of the learners before this one
        self._submits = 0  # pools submitted
        self.started_s = 0.0  # time.monotonic() when the current learner was started
        self.submitted_version = 0  # inbox version of the last pool submitted
        self._retry_of = 0  # the pool version a restart already retried (0: none)

    # ------------------------------------------------------------------ names (for tests)
    @property
    def weights_name(self) -> str:
        """Name of the weights segment (the learner writes, the handle reads)."""
        return self._weights_sv.name

    @property
    def pid(self) -> int | None:
        """PID of the current learner process, if one was started."""
        return None if self._proc is None else self._proc.pid

    # ------------------------------------------------------------------ lifecycle
    def start(self, wait: bool = True) -> None:
        """Spawn the learner from the last good weights; ``wait``: until it is ready."""
        if self._proc is not None and self._proc.is_alive():
            raise LearnerError("the learner is already running; stop() or restart() it")
        # a restart: the counts go on, the pool the learner had not finished is retried once
        skip = self.submitted_version  # pools trained before are not trained again
        unfinished = self._submits - self.finished() - int(
            self._carried["pools_superseded"] + self._status[_S["pools_superseded"]])
        if self.starts:
            for name in _COUNTERS:
                self._carried[name] += self._status[_S[name]]
        if self.starts and unfinished > 0:
            # latest wins: only the last pool is still in the inbox; older ones are lost
            self._carried["pools_superseded"] += unfinished - 1
            if self._retry_of != self.submitted_version:
                skip = self.submitted_version - 1  # the last pool is retried, once
                self._retry_of = self.submitted_version
            else:  # it died on this pool again: not a third time, counted as a failed pool
                self._carried["errors"] += 1
        for i in range(len(STATUS_FIELDS)):
            self._status[i] = 0.0
        self._control[_C_STOP] = 0.0
        ctx = _start_context(self._ctx)
        self.start_method = ctx.get_start_method()
        self._proc = ctx.Process(
            target=_learner_main, name="tdcr-learner", daemon=True,
            args=(self.spec, self._last_good.copy(), self._weights_sv.name, self._inbox_sv.name,
                  self.options.poll_interval_s, self._status, self._control, skip))
        self._proc.start()
        self.started_s = time.monotonic()
        self.starts += 1
        self._dead_noted = False
        if wait:
            self.wait_ready(self.options.ready_timeout_s)

    def wait_ready(self, timeout_s: float) -> None:
        """Block until the learner reports ready (LearnerError on death or timeout)."""
        end = time.monotonic() + timeout_s
        while self._status[_S["ready"]] != 1.0:
            if self._proc is None or not self._proc.is_alive():
                code = None if self._proc is None else self._proc.exitcode
                raise LearnerError(f"the learner exited before it was ready (exit code {code})")
            if time.monotonic() > end:
                raise LearnerError(f"the learner was not ready after {timeout_s:g} s")
            time.sleep(0.01)

    def is_alive(self) -> bool:
        """True while the learner process runs (a non-blocking waitpid). A death is counted
        once in ``deaths`` and its exit code kept in ``last_exitcode``."""
        if self._proc is None:
            return False
        if self._proc.is_alive():
            return True
        if not self._dead_noted:
            self._dead_noted = True
            self.last_exitcode = self._proc.exitcode
            if self._control[_C_STOP] == 0.0:
                self.deaths += 1
        return False

    def restart(self, wait: bool = True, stop_timeout_s: float = 5.0) -> None:
        """Stop the learner if it runs (killed after ``stop_timeout_s``), then start a new one
        from the last good weights; its counters carry on from this one's."""
        self.stop(stop_timeout_s)
        self.start(wait=wait)

    def stop(self, timeout_s: float = 5.0) -> None:
        """Ask the learner to stop; terminate, then kill it if it does not within timeout."""
        proc = self._proc
        if proc is None:
            return
        self._control[_C_STOP] = 1.0
        proc.join(timeout_s)
        if proc.is_alive():
            proc.terminate()
            proc.join(1.0)
        if proc.is_alive():
            proc.kill()
            proc.join(1.0)
        self.is_alive()
        self.last_exitcode = proc.exitcode
        self._proc = None

    def close(self) -> None:
        """Stop the learner and remove the shared segments."""
        self.stop()
        self._reader = None  # type: ignore[assignment]
        self._inbox = None  # type: ignore[assignment]
        self._weights_sv.close()
        self._inbox_sv.close()

    def __enter__(self) -> LearnerHandle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ the loop's calls
    def submit(self, tips_mm: np.ndarray, lengths_mm: np.ndarray | None = None,
               sent_xy_mm: np.ndarray | None = None) -> int:
        """Hand a pool to the learner without blocking; returns the pool's inbox version.

        Either ``submit(tips, lengths[, sent_xy])``: tips (n, >=2) x, y mm in frame B, cable
        lengths (n, 4) mm, the targets in force (n, 2) x, y mm in B (default: the tips); or
        ``submit(pool)`` with rows [x, y, l1, l2, l3, l4] (n, 6). 1 <= n <= capacity.
        """
        if lengths_mm is None:
            pool = tips_mm
            if pool.ndim != 2 or pool.shape[1] != 6:
                raise ValueError(f"pool needs rows [x, y, l1, l2, l3, l4] (n, 6), got "
                                 f"{pool.shape}")
            tips_mm, lengths_mm = pool[:, :2], pool[:, 2:]
        n = tips_mm.shape[0]
        if sent_xy_mm is None:
            sent_xy_mm = tips_mm[:, :2]
        if n == 0 or n > self.options.pool_capacity or lengths_mm.shape != (n, 4) \
                or tips_mm.ndim != 2 or tips_mm.shape[1] < 2 or sent_xy_mm.shape != (n, 2):
            raise ValueError(f"pool needs tips (n, 2), lengths (n, 4) and targets (n, 2) with "
                             f"1 <= n <= {self.options.pool_capacity}, got {tips_mm.shape}, "
                             f"{lengths_mm.shape} and {sent_xy_mm.shape}")
        stage = self._stage
        np.copyto(stage[:n, :2], tips_mm[:, :2], casting="same_kind")
        np.copyto(stage[:n, 2:6], lengths_mm, casting="same_kind")
        np.copyto(stage[:n, 6:8], sent_xy_mm, casting="same_kind")
        self.submitted_version = self._inbox.publish(self._stage_flat[:n * POOL_COLUMNS])
        self._submits += 1
        return self.submitted_version

    def poll_new_weights(self, into: np.ndarray) -> int | None:
        """If the learner published a new intact version, copy it into ``into`` (the live
        model's flat float32 buffer, n_params) and return the version; else None."""
        v = self._reader.try_read(into)
        if v is not None:
            np.copyto(self._last_good, into)
            self.version = v
        return v

    def finished(self) -> int:
        """Pools the learner has finished with: trained (published or refused), bad or failed."""
        st, c = self._status, self._carried
        return int(st[_S["updates"]] + st[_S["bad_pools"]] + st[_S["errors"]]
                   + c["updates"] + c["bad_pools"] + c["errors"])

    def wait_finished(self, count: int, timeout_s: float) -> bool:
        """Block up to ``timeout_s`` until :meth:`finished` reaches ``count`` (lockstep
        simulation only: a real-time loop never waits for the learner). True when it did."""
        deadline = time.monotonic() + timeout_s
        while self.finished() < count:
            if time.monotonic() > deadline or not self.is_alive():
                return False
            time.sleep(0.0005)
        return True

    def request_reset(self) -> None:
        """Ask the learner to restart its FTRL accumulator (e.g. the plant changed)."""
        self._control[_C_RESET] += 1.0

    def set_zero_mm(self, zero_mm) -> None:
        """Tell the learner the calibration's zero (4 module positions, mm), for its travel
        check of candidates (``online_training.travel_violation``), when it was not known at
        the start (``tdcr run --calibrate``); a restarted learner is told it again."""
        z = [float(v) for v in zero_mm]
        if len(z) != 4 or not all(math.isfinite(v) for v in z):
            raise ValueError(f"zero_mm = {zero_mm!r} must be 4 finite module positions (mm)")
        self.spec = dataclasses.replace(self.spec, zero_mm=tuple(z))
        self._control[_C_ZERO] = z
        self._control[_C_ZERO_VERSION] += 1.0

    # ------------------------------------------------------------------ supervision
    @property
    def last_good(self) -> np.ndarray:
        """Copy of the weights a restart begins from."""
        return self._last_good.copy()

    @property
    def ready(self) -> bool:
        """True once the current learner has built its trainer and polls its inbox."""
        return self._status[_S["ready"]] == 1.0

    def heartbeat_age_s(self) -> float:
        """Seconds since the learner's loop last went round (inf before it first did). It
        stops while an update trains (tens of ms) and for good when the learner hangs or dies."""
        beat = self._status[_S["heartbeat"]]
        return float("inf") if beat == 0.0 else time.monotonic() - beat

    def stats(self) -> dict[str, float]:
        """The learner's counters and the handle's read counters."""
        out = {name: float(self._status[i]) + self._carried.get(name, 0.0)
               for i, name in enumerate(STATUS_FIELDS)}
        r = self._reader
        out.update({"adopted_version": float(self.version), "starts": float(self.starts),
                    "deaths": float(self.deaths), "reads_torn": float(r.torn),
                    "reads_bad_checksum": float(r.bad_checksum),
                    "reads_bad_length": float(r.bad_length), "reads_busy": float(r.busy)})
        return out
