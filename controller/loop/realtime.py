"""Real-time setup of the loop thread and a garbage-collector pause around the cycle (Linux).

:func:`realtime_setup` asks for SCHED_FIFO, locked memory and CPU affinity. Each one that the
kernel refuses is logged as a warning that names the missing permission, and the loop goes on
without it; the returned :class:`RealtimeReport` says what was applied. Call it from the loop
thread: on Linux the scheduling policy and the affinity are per thread, the memory lock is per
process.

:class:`GcPause` freezes the objects that exist when the cycle starts (``gc.freeze``), turns the
automatic collector off, and collects only when the loop calls :meth:`GcPause.gap` with enough
slack before the next deadline.

:func:`hold_cpu_wakeup_latency` asks the kernel's PM QoS (``/dev/cpu_dma_latency``) to keep the
CPUs out of idle states slower to leave than a given latency, as cyclictest and tuned's
latency-performance profile do, for as long as the process lives.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import gc
import logging
import math
import os
import resource
import sys
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import Any

__all__ = ["CPU_LATENCY_DEVICE", "GIL_SWITCH_INTERVAL_S", "HELPER_RT_PRIORITY", "MCL_CURRENT",
           "MCL_FUTURE", "GcPause", "RealtimeReport", "compute_priority", "helper_priority",
           "hold_cpu_wakeup_latency", "normal_priority", "prepare_process", "realtime_setup"]

#: GIL switch interval of a process that runs a control loop (s); CPython's default is 5 ms
GIL_SWITCH_INTERVAL_S = 1e-4

#: SCHED_FIFO priority of a computation beside the ticking thread (compute_priority)
COMPUTE_RT_PRIORITY = 20
#: SCHED_FIFO priority of the controller's other threads in real time (helper_priority): below
#: a real-time tdcr sim (40) and the loop (loop.rt_priority, 50)
HELPER_RT_PRIORITY = 30

log = logging.getLogger(__name__)

# <sys/mman.h> on x86, x86-64, arm and aarch64 (alpha, sparc and powerpc use other values)
MCL_CURRENT = 1
MCL_FUTURE = 2


@dataclass(frozen=True)
class RealtimeReport:
    """What :func:`realtime_setup` applied; ``problems`` holds one message per refusal."""

    sched_fifo: bool
    priority: int | None
    memory_locked: bool
    cpus: tuple[int, ...] | None
    problems: tuple[str, ...]

    @property
    def complete(self) -> bool:
        """True when every requested measure was applied."""
        return not self.problems

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-ready form."""
        d = asdict(self)
        d["cpus"] = list(self.cpus) if self.cpus is not None else None
        d["problems"] = list(self.problems)
        return d


def _errno_name(exc: OSError) -> str:
    return errno.errorcode.get(exc.errno or 0, str(exc.errno))


def _check_cpus(cpu: int | Iterable[int] | None) -> frozenset[int] | None:
    if cpu is None:
        return None
    items = [cpu] if isinstance(cpu, int) else list(cpu)
    n = os.cpu_count() or 1
    if not items:
        raise ValueError("cpu must name at least one CPU (or be None for no pinning)")
    for c in items:
        if isinstance(c, bool) or not isinstance(c, int) or not 0 <= c < n:
            raise ValueError(f"cpu {c!r} is not a CPU of this machine (0..{n - 1})")
    return frozenset(items)


def _check_priority(priority: int) -> int:
    lo, hi = 1, 99
    if hasattr(os, "sched_get_priority_min"):
        lo = os.sched_get_priority_min(os.SCHED_FIFO)
        hi = os.sched_get_priority_max(os.SCHED_FIFO)
    if isinstance(priority, bool) or not isinstance(priority, int) or not lo <= priority <= hi:
        raise ValueError(f"SCHED_FIFO priority must be an int in [{lo}, {hi}], got {priority!r}")
    return priority


def _set_fifo(priority: int) -> str | None:
    if not hasattr(os, "sched_setscheduler"):
        return "SCHED_FIFO unavailable on this platform; the loop runs without real-time priority"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError as exc:
        rtprio = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
        return (f"SCHED_FIFO refused ({_errno_name(exc)}): run with CAP_SYS_NICE or as root, or "
                f"raise RLIMIT_RTPRIO (now {rtprio}) to >= {priority} (ulimit -r, LimitRTPRIO=); "
                "in a container the cgroup also needs a real-time budget; "
                "the loop runs without real-time priority")
    except OSError as exc:
        return (f"SCHED_FIFO refused ({_errno_name(exc)}: {exc.strerror}); "
                "the loop runs without real-time priority")
    return None


def _lock_memory() -> str | None:
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name, use_errno=True)
        fn = libc.mlockall
    except (OSError, AttributeError):
        return "mlockall unavailable (no C library found); pages may be paged out in the cycle"
    fn.argtypes = [ctypes.c_int]
    fn.restype = ctypes.c_int
    if fn(MCL_CURRENT | MCL_FUTURE) == 0:
        return None
    code = ctypes.get_errno()
    name = errno.errorcode.get(code, str(code))
    if code in (errno.ENOMEM, errno.EPERM):
        soft = resource.getrlimit(resource.RLIMIT_MEMLOCK)[0]
        limit = "unlimited" if soft == resource.RLIM_INFINITY else f"{soft // 1024} KiB"
        return (f"mlockall refused ({name}): run with CAP_IPC_LOCK or as root, or raise "
                f"RLIMIT_MEMLOCK (now {limit}) above the process size (ulimit -l unlimited, "
                "LimitMEMLOCK=infinity); pages may be paged out during the cycle")
    return f"mlockall refused ({name}: {os.strerror(code)}); pages may be paged out in the cycle"


def _set_affinity(cpus: frozenset[int]) -> tuple[str | None, tuple[int, ...] | None]:
    if not hasattr(os, "sched_setaffinity"):
        return "CPU affinity unavailable on this platform; the loop thread is not pinned", None
    try:
        os.sched_setaffinity(0, cpus)
    except OSError as exc:
        allowed = sorted(os.sched_getaffinity(0))
        hint = (f"CPUs {sorted(cpus)} are not in this process's allowed set {allowed} "
                "(cpuset cgroup or taskset)" if exc.errno == errno.EINVAL
                else "needs CAP_SYS_NICE to pin another user's thread")
        return (f"CPU affinity refused ({_errno_name(exc)}): {hint}; "
                "the loop thread is not pinned"), None
    return None, tuple(sorted(os.sched_getaffinity(0)))


#: the kernel's PM QoS request for the CPUs' wake-up latency (held while the file is open)
CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"
_cpu_latency_fd: int | None = None


def hold_cpu_wakeup_latency(max_us: int = 0, device: str = CPU_LATENCY_DEVICE) -> str | None:
    """Keep every CPU out of idle states slower than ``max_us`` to wake from, until the process
    ends (the kernel drops the request when its file is closed). Returns None when held (or
    already held by this process), else the reason it is not.

    Why: a CPU that waits in a deep idle state (a halted vCPU on a VM, a C-state on a PC) wakes
    a sleeping thread late. Measured on a 2-vCPU VM of this project's CI kind (cpuidle
    haltpoll), a SCHED_FIFO thread sleeping to 1 ms deadlines for 20 s: 99-640 wake-ups over
    1 ms, up to 21 over 4 ms (max 2.7-9.5 ms) without the request; none over 1 ms (max 0.37 ms)
    with 0 us held. The price: idle CPUs poll instead of halting, so they draw power (on a VM
    their host sees them busy) while a real-time run or ``tdcr sim`` is up.
    """
    global _cpu_latency_fd
    if _cpu_latency_fd is not None:
        return None
    if isinstance(max_us, bool) or not isinstance(max_us, int) or not 0 <= max_us < 2**31:
        raise ValueError(f"max_us must be an int in [0, 2**31), got {max_us!r}")
    try:
        fd = os.open(device, os.O_WRONLY | os.O_CLOEXEC)
    except OSError as exc:
        hint = ("needs root, or write access for your group (deploy/99-tdcr-realtime.rules)"
                if exc.errno in (errno.EACCES, errno.EPERM) else "no PM QoS on this kernel")
        return (f"CPU wake-up latency not held ({device}: {_errno_name(exc)}, {hint}); "
                "an idle CPU may wake the loop late")
    try:
        os.write(fd, int(max_us).to_bytes(4, sys.byteorder, signed=True))
    except OSError as exc:
        os.close(fd)
        return f"CPU wake-up latency not held ({device}: write refused, {_errno_name(exc)})"
    _cpu_latency_fd = fd
    return None


def realtime_setup(cpu: int | Iterable[int] | None = None, priority: int = 50, *,
                   sched_fifo: bool = True, lock_memory: bool = True,
                   warn: bool = True,
                   switch_interval_s: float | None = GIL_SWITCH_INTERVAL_S) -> RealtimeReport:
    """Apply SCHED_FIFO at ``priority``, mlockall and (when ``cpu`` is given) CPU affinity.

    ``switch_interval_s`` sets the interpreter's GIL switch interval for the process (None:
    leave it): a loop thread that wakes while another thread (the run-log writer, the live
    view) holds the GIL waits up to this long for it, 5 ms by default in CPython.

    Never raises for a refused permission: each refusal becomes a warning (when ``warn``) and a
    line in the report's ``problems``. Raises ValueError for a priority outside the SCHED_FIFO
    range or a CPU the machine does not have. Call from the thread that runs the loop.
    """
    prio = _check_priority(priority)
    cpus = _check_cpus(cpu)
    if switch_interval_s is not None:
        sys.setswitchinterval(switch_interval_s)
    problems: list[str] = []
    fifo_ok = False
    if sched_fifo:
        msg = _set_fifo(prio)
        fifo_ok = msg is None
        if msg:
            problems.append(msg)
    locked = False
    if lock_memory:
        msg = _lock_memory()
        locked = msg is None
        if msg:
            problems.append(msg)
    applied_cpus = None
    if cpus is not None:
        msg, applied_cpus = _set_affinity(cpus)
        if msg:
            problems.append(msg)
    if warn:
        for msg in problems:
            log.warning(msg)
    return RealtimeReport(sched_fifo=fifo_ok, priority=prio if fifo_ok else None,
                          memory_locked=locked, cpus=applied_cpus, problems=tuple(problems))


def helper_priority(priority: int = HELPER_RT_PRIORITY, warn: bool = True) -> bool:
    """SCHED_FIFO at ``priority`` for the calling thread and the threads it starts from now on
    (they inherit it): the run-log and CAN-log writers, the master heartbeat, the live view.

    Why: the loop thread needs the GIL these threads hold now and then; a SCHED_OTHER thread
    that holds it can be preempted by any other process for a scheduler slice, and the loop
    waits that long (measured on a loaded 2-vCPU VM: lateness spikes of 1-2 ms every 0.25 s,
    the writers' interval, and 9 overruns in 40 s). At a real-time priority below the loop's
    and the emulated rig's, they run their short bursts without being preempted by the rest of
    the machine. Returns True when applied; a refusal is a warning (when ``warn``), not an
    error. A process that the caller forks or spawns later inherits it: the learner drops it.
    """
    msg = _set_fifo(_check_priority(priority))
    if msg and warn:
        log.warning("helper threads: %s", msg.replace("the loop runs", "they run"))
    return msg is None


def compute_priority() -> None:
    """For a computation thread started by a SCHED_FIFO thread that keeps ticking beside it
    (``RigIO.run_while_holding``): SCHED_FIFO at :data:`COMPUTE_RT_PRIORITY`, below the ticking
    thread (30) and the master heartbeat (45). At normal priority it would be preempted by any
    other process while holding the GIL, and the ticks and the heartbeat wait for the GIL as
    long (measured: 331 ms without a master heartbeat during the registration fit on a loaded
    2-vCPU VM, EMCY 0x8130). Nothing is changed when the caller is not SCHED_FIFO."""
    if not hasattr(os, "sched_setscheduler") or os.sched_getscheduler(0) != os.SCHED_FIFO:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(COMPUTE_RT_PRIORITY))
    except OSError as exc:  # pragma: no cover - lowering a FIFO priority is allowed
        log.debug("compute thread priority: %s", exc)


def normal_priority() -> None:
    """Back to SCHED_OTHER for the calling thread (after :func:`helper_priority`, once the
    drives are shut down: e.g. before an offline training that would otherwise hold a CPU)."""
    if hasattr(os, "sched_setscheduler") and os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def prepare_process(lock_memory: bool = True, warn: bool = True) -> bool:
    """Do the process-wide slow parts of the real-time set-up now, before the drives are brought
    up: the GIL switch interval (:data:`GIL_SWITCH_INTERVAL_S`), the CPUs' wake-up latency
    (:func:`hold_cpu_wakeup_latency`, 0 us), a full garbage collection then ``gc.freeze`` (so
    that :class:`GcPause` later only scans what is new), and ``mlockall`` (when
    ``lock_memory``). Returns True when memory is locked.

    Why before: both hold the process for long (measured on this machine kind with the model
    loaded: ``gc.collect`` 0.20 s with the GIL held, ``mlockall`` 0.15 s with the address space
    locked), and after bring-up no thread of the process, the master heartbeat's included, may
    pause that long (the drives' heartbeat consumer times out after 0.3 s).
    """
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)  # a waiting thread gets the GIL in 0.1 ms
    msg = hold_cpu_wakeup_latency()
    if msg and warn:
        log.warning(msg)
    gc.collect()
    gc.freeze()
    if not lock_memory:
        return False
    msg = _lock_memory()
    if msg and warn:
        log.warning(msg)
    return msg is None


class GcPause:
    """Keep the garbage collector out of the cycle; collect only in a gap the loop offers.

    ``with GcPause() as gcp:`` collects fully, freezes every existing object (they are never
    scanned again), and disables automatic collection. ``gcp.gap(slack_s)`` after a tick runs
    ``gc.collect(generation)`` when at least ``threshold`` objects were allocated since the last
    collection and ``slack_s`` (s until the next deadline) is at least ``min_slack_s``; every
    ``full_every``-th of them is a full collection (frozen objects are never scanned). On exit
    the collector's previous state is restored and the frozen objects are released.
    """

    def __init__(self, threshold: int = 700, generation: int = 1,
                 min_slack_s: float = 1e-3, full_every: int = 50) -> None:
        if isinstance(threshold, bool) or not isinstance(threshold, int) or threshold < 1:
            raise ValueError(f"threshold must be an int >= 1, got {threshold!r}")
        if generation not in (0, 1, 2):
            raise ValueError(f"generation must be 0, 1 or 2, got {generation!r}")
        slack = float(min_slack_s)
        if not math.isfinite(slack) or slack < 0.0:
            raise ValueError(f"min_slack_s must be a finite number of s >= 0, got {min_slack_s!r}")
        if isinstance(full_every, bool) or not isinstance(full_every, int) or full_every < 1:
            raise ValueError(f"full_every must be an int >= 1, got {full_every!r}")
        self.full_every = full_every
        self.threshold = threshold
        self.generation = generation
        self.min_slack_s = slack
        self.collections = 0
        self.max_collect_s = 0.0
        self._was_enabled = True
        self._active = False

    def __enter__(self) -> GcPause:
        if self._active:
            raise RuntimeError("GcPause is already active")
        self._was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        self._active = True
        return self

    def __exit__(self, *exc: object) -> None:
        self._active = False
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()

    def gap(self, slack_s: float) -> bool:
        """Collect if due and ``slack_s`` allows; returns True when it collected."""
        if slack_s < self.min_slack_s or gc.get_count()[0] < self.threshold:
            return False
        t0 = time.perf_counter()
        full = (self.collections + 1) % self.full_every == 0
        gc.collect(2 if full else self.generation)
        dt = time.perf_counter() - t0
        self.collections += 1
        if dt > self.max_collect_s:
            self.max_collect_s = dt
        return True
