"""Driver for the rig's four Maxon EPOS4 drives over CANopen (CiA 301 / CiA 402, CSP mode).

Two phases:

1. **Bring-up** (:meth:`Epos4Drives.bring_up`) with the canopen library: NMT reset and boot-up
   wait, SDO configuration (CSP, interpolation period = cycle, following-error window, software
   position limits, velocity and acceleration limits, heartbeat producer on the drive and
   consumer of the master's heartbeat), PDO mapping written in pre-operational, NMT start; then
   the CiA 402 state machine is walked to operation enabled (fault reset included) over PDOs.
2. **Cyclic phase**, in the caller's thread, no canopen threads in the way: :meth:`tick` packs
   and sends the prebuilt RPDOs then SYNC (and the master heartbeat when due); :meth:`poll`
   drains received frames without blocking (TPDO, EMCY, heartbeat) into preallocated arrays and
   detects missing heartbeats / TPDOs by counting cycles.

**Master heartbeat.** The drives' heartbeat consumer (0x1016, ``master_heartbeat_timeout_ms``)
is armed in bring-up and switched off in :meth:`shutdown`; in between a drive faults (EMCY
0x8130) whenever the master's heartbeat pauses that long. :meth:`tick` sends it every
``heartbeat_ms`` of cycles, and a small producer thread of this object (``master-heartbeat``,
started in :meth:`bring_up` before the consumers are armed, stopped in :meth:`shutdown` after
they are switched off) sends it whenever none went out for :attr:`Epos4Drives.heartbeat_backup_s`
of wall time (1.5 periods, at most half the consumer's timeout), whatever the caller's thread
is doing: preparing a model, starting the learner, fitting a registration, locking memory.
While the cycle runs the tick's heartbeats keep it silent, so the thread adds no frames and
no contention to the cycle. The safety case: a CSP drive moves only on new targets, so a
master that stops ticking leaves it holding its last target; the consumer is there to catch a
dead master process or a broken link, and a thread of that process catches both as well (a
dead process takes the thread with it; a broken link loses its frames). A drive is never left
without the consumer while the controller owns it. Sending from two threads is safe on every
transport we use (python-can-remote's websocket serialises ``sendall`` under its own lock, a
SocketCAN raw socket writes one frame per ``send`` syscall, python-can's virtual bus puts
copies on thread-safe queues; ``LoggedBus``'s ring takes a lock per producer), so no lock of
ours is taken per tick. In lockstep the emulated drives' consumer runs on simulated time, which
only advances with SYNCs, so the thread's extra wall-clock heartbeats change nothing there.

A send that fails (ENOBUFS, full transmit queue: ``can.CanOperationError``; a broken
connection: ``OSError``) is counted in ``tx_dropped`` and never retried in the tick; a failed
receive raises :class:`Epos4Error` after latching the safe state. Any drive fault, EMCY or
lost drive (once the drives were enabled) latches a safe state: all drives get quick stop and
targets hold the last actual positions; :meth:`fault_reset` (or :meth:`enable`) clears faults
and re-enables. :meth:`shutdown` quick-stops and disables the drives.

Units: positions in mm of module travel (+ = tendon pulled in), currents in mA; counts only
inside this module (``DriveUnits`` from the rig's ``DrivesConfig``).
"""

from __future__ import annotations

import collections
import enum
import logging
import math
import os
import select
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import canopen
import numpy as np
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from firmware_bridge import cia402
from firmware_bridge import epos4_od as eod
from firmware_bridge import pdo_frames as pf
from firmware_bridge.cia402 import State
from firmware_bridge.drive_units import DriveUnits
from firmware_bridge.emcy import EmcyFrameError, EmcyMessage, parse_emcy

__all__ = [
    "HEARTBEAT_RT_PRIORITY",
    "MASTER_NODE_ID",
    "DriveStatus",
    "Epos4Drives",
    "Epos4Error",
    "SafeCause",
    "SdoConfigError",
]

log = logging.getLogger(__name__)

MASTER_NODE_ID = 0x7F  #: node id of this master in its heartbeat (COB-ID 0x77F)
#: SCHED_FIFO priority the master-heartbeat thread asks for (best effort): above the helper
#: threads and a CPU-bound computation of the caller (which may run SCHED_FIFO as well and, at
#: an equal priority, would never yield the CPU to it), below the control loop (50)
HEARTBEAT_RT_PRIORITY = 45
BOOTUP_TIMEOUT_S = 3.0
SDO_TIMEOUT_S = 0.5
LOCKSTEP_TPDO_WAIT_S = 2.0  #: lockstep: longest wall wait for a SYNC's TPDOs in enable/shutdown
LOCKSTEP_SDO_TIMEOUT_S = 5.0  #: lockstep: an SDO's wall-clock timeout (the hardware's: 0.5 s)
LOCKSTEP_BOOTUP_TIMEOUT_S = 15.0  #: lockstep: boot-up wait after NMT reset (hardware: 3 s)
NMT_NAMES = {0x00: "boot-up", 0x04: "stopped", 0x05: "operational", 0x7F: "pre-operational"}


class SafeCause(enum.Enum):
    """Why the drives latched their safe state (``Epos4Drives.safe_cause``); the text beside
    it, ``safe_reason``, names the drive and the figures."""

    NONE = "none"  # not in the safe state
    EMCY = "emcy"  # a drive sent an EMCY (``fault`` holds it)
    FAULT = "fault"  # a drive's statusword says FAULT, no EMCY seen
    BUS = "bus"  # the CAN transport itself failed (``bus_failed``)
    TPDO_LOST = "tpdo_lost"  # a drive's TPDO1 overdue
    HEARTBEAT_LOST = "heartbeat_lost"  # a drive's heartbeat overdue
    REBOOTED = "rebooted"  # a drive's boot-up message: it was reset
    LEFT_OPERATIONAL = "left_operational"  # a drive left NMT operational (stopped, pre-op)
    BAD_TARGET = "bad_target"  # the caller's target is no finite int32 position


class Epos4Error(RuntimeError):
    """Bring-up, configuration or enable failed; the message names the drive and the cause."""


class SdoConfigError(Epos4Error):
    """An SDO transfer was aborted or timed out: names the node, object and abort code."""

    def __init__(self, node_id: int, index: int, sub: int, what: str,
                 code: int | None = None) -> None:
        self.node_id, self.index, self.sub, self.code = node_id, index, sub, code
        super().__init__(f"node {node_id}: SDO {what} 0x{index:04X}:{sub:02X} failed: " + (
            f"abort 0x{code:08X} ({eod.abort_name(code)})" if code is not None
            else "no response (timeout)"))


@dataclass(frozen=True)
class DriveStatus:
    """Snapshot of one drive: state, position in mm, current in mA, fault and link health."""

    node_id: int
    state: State | None
    statusword: int
    position_mm: float
    current_ma: int
    nmt_state: int
    fault: EmcyMessage | None
    lost: str  # "" when fine, else why ("no heartbeat for 35 cycles", ...)


class Epos4Drives:
    """The four EPOS4 drives of a rig on an open python-can bus (the caller owns the bus)."""

    def __init__(self, bus: can.BusABC, rig: Any, *, eds_path: str | Path = eod.EDS_PATH,
                 master_node_id: int | None = None, sdo_timeout: float = SDO_TIMEOUT_S,
                 bootup_timeout: float = BOOTUP_TIMEOUT_S, lockstep: bool = False) -> None:
        d = rig.drives
        if master_node_id is None:
            master_node_id = d.master_node_id
        self.bus = bus
        self.node_ids = tuple(int(n) for n in d.node_ids)
        if master_node_id in self.node_ids:
            raise Epos4Error(f"master node id {master_node_id} collides with drives.node_ids "
                             f"{list(self.node_ids)}")
        cycle_ms = 1000.0 / rig.loop.rate_hz
        if abs(cycle_ms - round(cycle_ms)) > 1e-9 or not 1 <= round(cycle_ms) <= 255:
            raise Epos4Error(f"loop.rate_hz = {rig.loop.rate_hz:g} gives a {cycle_ms:g} ms cycle; "
                             "the EPOS4 interpolation period needs whole ms in 1..255")
        self.cycle_ms = round(cycle_ms)
        self.units = DriveUnits.from_drives(d)
        self.drives_cfg = d
        self.master_node_id = master_node_id
        self.eds_path = str(eds_path)
        if lockstep:
            # a lockstep simulator is never late on purpose: its wall-clock limits only catch a
            # dead one, and a machine busy with other work (a real-time process at SCHED_FIFO
            # beside it) must not time a configuration read out (seen at 0.5 s)
            sdo_timeout = max(sdo_timeout, LOCKSTEP_SDO_TIMEOUT_S)
            bootup_timeout = max(bootup_timeout, LOCKSTEP_BOOTUP_TIMEOUT_S)
        self.sdo_timeout = sdo_timeout
        self.bootup_timeout = bootup_timeout
        #: the bus is a lockstep simulator (each SYNC is one simulated cycle): the driver's own
        #: ticking (enable, shutdown) waits for each SYNC's TPDOs instead of the wall clock, so
        #: that the number of SYNCs it takes, hence simulated time, does not depend on load
        self.lockstep = lockstep
        n = len(self.node_ids)
        # limits in cycles: a heartbeat is expected once per heartbeat period, so it is lost
        # after that period plus heartbeat_timeout_cycles; TPDO1 comes every cycle.
        self.heartbeat_limit = math.ceil(d.heartbeat_ms / self.cycle_ms) + \
            d.heartbeat_timeout_cycles
        self.tpdo_limit = int(d.tpdo_timeout_cycles)
        self._hb_every = max(1, round(d.heartbeat_ms / self.cycle_ms))
        #: the producer thread sends a heartbeat when none went out for this long (wall s)
        self.heartbeat_backup_s = min(1.5 * d.heartbeat_ms,
                                      0.5 * d.master_heartbeat_timeout_ms) / 1000.0
        self._hb_sent_at = 0.0  # monotonic s of the last master heartbeat sent (any thread)
        self._hb_stop = threading.Event()
        self._hb_thread: threading.Thread | None = None
        self.heartbeats_from_thread = 0  # master heartbeats the producer thread sent
        # cyclic state (preallocated)
        self.position_counts = np.zeros(n, dtype=np.int64)
        self.position_mm = np.zeros(n, dtype=np.float64)
        self.current_ma = np.zeros(n, dtype=np.int64)
        self.statusword = [0] * n
        self.state: list[State | None] = [None] * n
        self.nmt_state = [0] * n
        self.controlword = [0] * n
        self.tpdo_age = [0] * n
        self.current_age = [0] * n  # SYNCs since the last TPDO2 (current)
        self._current_seen = [False] * n
        self.hb_age = [0] * n
        self.lost = [""] * n
        self.fault: list[EmcyMessage | None] = [None] * n
        self.emcy_log: collections.deque[EmcyMessage] = collections.deque(maxlen=256)
        self._hold_counts = [0] * n
        self._target_counts = [0] * n
        self.goal = State.SWITCH_ON_DISABLED
        self.safe_state = False
        self.safe_reason = ""
        self.safe_cause = SafeCause.NONE
        self.bus_failed = ""  # why the transport itself failed ("" while it works)
        self.cycle = 0
        self.tx_dropped = 0
        self.rx_frames = 0
        self.rx_bad = 0  # frames on our COB-IDs that did not parse
        self.rx_errors = 0  # receive calls that raised a can.CanError
        self.frames = pf.RpdoFrames(self.node_ids, master_node_id)
        self.router = pf.FrameRouter(self.node_ids)
        self.network: canopen.Network | None = None
        self._nodes: dict[int, canopen.RemoteNode] = {}
        self._cyclic = False
        self._armed = False

    # ================================================================== bring-up
    def bring_up(self, enable: bool = True, timeout: float = 5.0) -> None:
        """Reset, configure, map PDOs, start the nodes and (``enable``) enable operation.

        Starts the master-heartbeat thread before the drives' consumers are armed; if bring-up
        fails before the cyclic phase the thread is stopped again (the caller cannot tick)."""
        self.start_heartbeat()
        cyclic = False
        self._start_network()
        try:
            self._reset_and_wait_bootup()
            for node_id in self.node_ids:
                self._configure(self._nodes[node_id])
            for node_id in self.node_ids:
                self._map_pdos(self._nodes[node_id])
            for node_id in self.node_ids:
                self.network.send_message(0, bytes([0x01, node_id]))  # NMT start
            cyclic = True
        finally:
            self._stop_network()
            if not cyclic:
                self.stop_heartbeat()
        self._cyclic = True
        self.nmt_state = [0x05] * len(self.node_ids)
        self.tpdo_age = [0] * len(self.node_ids)
        self.current_age = [0] * len(self.node_ids)
        self._current_seen = [False] * len(self.node_ids)
        self.hb_age = [0] * len(self.node_ids)
        if enable:
            self.enable(timeout)

    # ================================================================== master heartbeat
    def start_heartbeat(self) -> None:
        """Start the master-heartbeat producer thread (idempotent; see the module docstring)."""
        if self._hb_thread is not None and self._hb_thread.is_alive():
            return
        self._hb_stop.clear()
        self._hb_thread = threading.Thread(target=self._heartbeat_main, name="master-heartbeat",
                                           daemon=True)
        self._hb_thread.start()

    def stop_heartbeat(self, timeout: float = 1.0) -> None:
        """Stop the producer thread and wait for it (``timeout`` s)."""
        self._hb_stop.set()
        th = self._hb_thread
        if th is not None and th is not threading.current_thread():
            th.join(timeout)
        self._hb_thread = None

    @property
    def cyclic(self) -> bool:
        """True from :meth:`bring_up` to :meth:`shutdown`: the drives are in cyclic operation
        (enabled, or meant to be) and :meth:`shutdown` has work to do."""
        return self._cyclic

    @property
    def heartbeat_thread_alive(self) -> bool:
        """True while the master-heartbeat producer thread runs."""
        return self._hb_thread is not None and self._hb_thread.is_alive()

    def _heartbeat_main(self) -> None:
        """Body of the producer: a heartbeat whenever none went out for heartbeat_backup_s."""
        gap = self.heartbeat_backup_s
        frame = self.frames.heartbeat
        stop = self._hb_stop
        if hasattr(os, "sched_setscheduler"):
            try:  # this thread only; refused without the privilege: normal priority
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(HEARTBEAT_RT_PRIORITY))
            except OSError as exc:
                log.debug("master heartbeat thread at normal priority: %s", exc)
        while not stop.is_set():
            now = time.monotonic()
            wait = self._hb_sent_at + gap - now
            if wait > 0.0:
                stop.wait(wait)
                continue
            try:
                self.bus.send(frame)
                self.heartbeats_from_thread += 1
            except (can.CanError, OSError, ValueError):  # full queue, socket gone, bus closed
                self.tx_dropped += 1
            self._hb_sent_at = now

    def _start_network(self) -> None:
        if self.network is None:
            self.network = canopen.Network(self.bus)
            for node_id in self.node_ids:
                node = canopen.RemoteNode(node_id, self.eds_path)
                node.sdo.RESPONSE_TIMEOUT = self.sdo_timeout
                node.sdo.MAX_RETRIES = 1  # one try (0 would count down past zero: forever)
                self.network.add_node(node)
                self._nodes[node_id] = node
        self.network.notifier = can.Notifier(self.bus, self.network.listeners, 0.02)

    def _stop_network(self) -> None:
        if self.network is not None and self.network.notifier is not None:
            self.network.notifier.stop(1.0)
            self.network.notifier = None

    def _reset_and_wait_bootup(self) -> None:
        booted: set[int] = set()
        done = threading.Event()

        def on_bootup(can_id: int, data: bytearray, timestamp: float) -> None:
            if len(data) == 1 and data[0] == 0:
                booted.add(can_id - 0x700)
                if booted >= set(self.node_ids):
                    done.set()

        assert self.network is not None
        for node_id in self.node_ids:
            self.network.subscribe(0x700 + node_id, on_bootup)
        try:
            for node_id in self.node_ids:
                self.network.send_message(0, bytes([0x81, node_id]))  # NMT reset node
            if not done.wait(self.bootup_timeout):
                missing = sorted(set(self.node_ids) - booted)
                raise Epos4Error(f"no boot-up message from node(s) {missing} within "
                                 f"{self.bootup_timeout:g} s after NMT reset (wrong node id, bus "
                                 "or bit rate, drive unpowered?)")
        finally:
            for node_id in self.node_ids:
                self.network.unsubscribe(0x700 + node_id, on_bootup)

    @staticmethod
    def _var(node: canopen.RemoteNode, index: int, sub: int) -> Any:
        """The SDO variable of index:sub, typed by the EDS."""
        obj = node.object_dictionary[index]
        if isinstance(obj, (canopen.objectdictionary.ODRecord, canopen.objectdictionary.ODArray)):
            return node.sdo[index][sub]
        return node.sdo[index]

    def _sdo_write(self, node: canopen.RemoteNode, index: int, sub: int, value: int) -> None:
        try:
            self._var(node, index, sub).raw = value
        except SdoAbortedError as exc:
            raise SdoConfigError(node.id, index, sub, f"write {value}", exc.code) from None
        except SdoCommunicationError:
            raise SdoConfigError(node.id, index, sub, f"write {value}") from None

    def _sdo_get(self, node: canopen.RemoteNode, index: int, sub: int) -> int:
        """SDO read decoded by the EDS type (signed where the object is)."""
        try:
            return int(self._var(node, index, sub).raw)
        except SdoAbortedError as exc:
            raise SdoConfigError(node.id, index, sub, "read", exc.code) from None
        except SdoCommunicationError:
            raise SdoConfigError(node.id, index, sub, "read") from None

    def _sdo_read(self, node: canopen.RemoteNode, index: int, sub: int = 0) -> int:
        try:
            return int.from_bytes(node.sdo.upload(index, sub), "little")
        except SdoAbortedError as exc:
            raise SdoConfigError(node.id, index, sub, "read", exc.code) from None
        except SdoCommunicationError:
            raise SdoConfigError(node.id, index, sub, "read") from None

    def read_object(self, node_id: int, index: int, sub: int = 0) -> int:
        """SDO-read an unsigned object value (bring-up / diagnostics only, not in the loop)."""
        self._start_network()
        try:
            return self._sdo_read(self._nodes[node_id], index, sub)
        finally:
            self._stop_network()

    def _configure(self, node: canopen.RemoteNode) -> None:
        vendor = self._sdo_read(node, eod.IDENTITY, 1)
        if vendor != eod.MAXON_VENDOR_ID:
            raise Epos4Error(f"node {node.id}: vendor id 0x{vendor:08X} is not maxon "
                             f"(0x{eod.MAXON_VENDOR_ID:08X}); is this an EPOS4?")
        d, u = self.drives_cfg, self.units
        rpm = u.mm_s_to_rpm(d.max_velocity_mm_s)
        consumer_ms = d.master_heartbeat_timeout_ms
        if self._sdo_get(node, eod.INTERPOLATION_PERIOD, 2) != -3:  # may be read-only: ms
            self._sdo_write(node, eod.INTERPOLATION_PERIOD, 2, -3)
        for index, sub, value in (
            (eod.MODES_OF_OPERATION, 0, cia402.CSP_MODE),
            (eod.INTERPOLATION_PERIOD, 1, self.cycle_ms),
            (eod.FOLLOWING_ERROR_WINDOW, 0, u.mm_to_counts(d.following_error_window_mm)),
            (eod.SOFTWARE_LIMIT, 1, u.mm_to_counts(d.position_min_mm)),
            (eod.SOFTWARE_LIMIT, 2, u.mm_to_counts(d.position_max_mm)),
            (eod.MAX_PROFILE_VELOCITY, 0, rpm),
            (eod.MAX_MOTOR_SPEED, 0, rpm),
            (eod.MAX_ACCELERATION, 0, u.mm_s2_to_rpm_s(d.max_accel_mm_s2)),
            (eod.PRODUCER_HEARTBEAT, 0, d.heartbeat_ms),
            (eod.CONSUMER_HEARTBEAT, 1, self.master_node_id << 16 | consumer_ms),
        ):
            self._sdo_write(node, index, sub, value)
        mode = self._sdo_get(node, eod.MODES_DISPLAY, 0)
        if mode != cia402.CSP_MODE:
            raise Epos4Error(f"node {node.id}: mode of operation display 0x6061 = {mode} after "
                             f"selecting CSP ({cia402.CSP_MODE}); the drive refused the mode")

    def _map_pdos(self, node: canopen.RemoteNode) -> None:
        """CiA 301 procedure: disable, clear, write entries, set count, set type, enable."""
        nid = node.id
        for k in range(eod.PDO_COUNT):
            for comm in (eod.RPDO_COMM + k, eod.TPDO_COMM + k):
                base = 0x200 + 0x100 * k if comm < eod.TPDO_COMM else 0x180 + 0x100 * k
                self._sdo_write(node, comm, 1, eod.COB_ID_INVALID | (base + nid))
        for comm, mapping, cob, entries, ttype in (
            (eod.RPDO_COMM, eod.RPDO_MAP, 0x200 + nid, pf.RPDO1_MAP, 1),
            (eod.TPDO_COMM, eod.TPDO_MAP, 0x180 + nid, pf.TPDO1_MAP, 1),
            (eod.TPDO_COMM + 1, eod.TPDO_MAP + 1, 0x280 + nid, pf.TPDO2_MAP,
             pf.CURRENT_EVERY_N_SYNC),
        ):
            self._sdo_write(node, mapping, 0, 0)
            for i, entry in enumerate(entries, 1):
                self._sdo_write(node, mapping, i, entry)
            self._sdo_write(node, mapping, 0, len(entries))
            self._sdo_write(node, comm, 2, ttype)
            self._sdo_write(node, comm, 1, cob)

    # ================================================================== enable / faults
    def enable(self, timeout: float = 2.0) -> None:
        """Walk every drive to operation enabled (resetting faults), ticking at the cycle."""
        self.fault_reset()
        self._run_until(lambda: self._armed, timeout, "operation enabled")

    def fault_reset(self) -> None:
        """Clear the latched safe state and faults; following ticks reset and re-enable."""
        self.safe_state = False
        self.safe_reason = ""
        self.safe_cause = SafeCause.NONE
        self.fault = [None] * len(self.node_ids)
        self.lost = [""] * len(self.node_ids)
        self.goal = State.OPERATION_ENABLED
        self._armed = False

    def _run_until(self, done: Any, timeout: float, what: str) -> None:
        period = self.cycle_ms / 1000.0
        deadline = time.monotonic() + timeout
        next_t = time.monotonic()
        while True:
            self.poll()
            if done():
                return
            if time.monotonic() > deadline:
                raise Epos4Error(f"drives did not reach {what} within {timeout:g} s: " +
                                 "; ".join(self._describe(i) for i in range(len(self.node_ids))))
            self.tick(None)
            if self.lockstep:
                self.wait_for_tpdos(LOCKSTEP_TPDO_WAIT_S)
                continue
            # no catch-up bursts after a stall: cycle counts must track time
            next_t = max(next_t + period, time.monotonic())
            time.sleep(max(0.0, next_t - time.monotonic()))

    def _describe(self, i: int) -> str:
        st = self.state[i]
        text = f"node {self.node_ids[i]} {st.name if st is not None else 'no statusword'}"
        if self.fault[i] is not None:
            text += f" ({self.fault[i].name})"
        if self.lost[i]:
            text += f" [{self.lost[i]}]"
        return text

    def _enter_safe_state(self, cause: SafeCause, reason: str) -> None:
        """Latch the safe state (quick stop all) once the drives were enabled; before that a
        fault only shows in ``fault`` / ``lost`` and the enable sequence keeps resetting. The
        first cause is kept."""
        if not self._armed:
            return
        if not self.safe_state:
            log.warning("EPOS4 safe state: %s", reason)
            self.safe_state = True
            self.safe_reason = reason
            self.safe_cause = cause
        self.goal = State.QUICK_STOP_ACTIVE

    # ================================================================== cyclic phase
    def tick(self, targets_mm: Sequence[float] | np.ndarray | None) -> None:
        """Send RPDO1 of every drive (controlword, target) then SYNC; master heartbeat when due.

        ``targets_mm``: module positions in mm (None: keep the last targets). Drives that are
        not enabled, and all drives in the safe state, are sent their last actual position.
        """
        if not self._cyclic:
            raise Epos4Error("tick() before bring_up(): the drives are not configured")
        n = len(self.node_ids)
        if targets_mm is not None and len(targets_mm) != n:
            raise ValueError(f"tick() needs {n} targets in mm (one per tendon), got "
                             f"{len(targets_mm)}")
        send = self.bus.send
        for i in range(n):
            st = self.state[i]
            if st != State.OPERATION_ENABLED or self.safe_state:
                target = self._hold_counts[i]  # last actual position
            elif targets_mm is None:
                target = self._target_counts[i]  # hold the last commanded target
            else:
                counts = float(targets_mm[i]) * self.units.counts_per_mm
                if math.isfinite(counts) and abs(counts) < 2**31 - 1:
                    target = round(counts)
                else:
                    target = self._target_counts[i]
                    self._enter_safe_state(
                        SafeCause.BAD_TARGET, f"tendon {i + 1} target {targets_mm[i]!r} mm is "
                        "not a finite int32 position; holding")
            cw = cia402.controlword_towards(st, self.goal, self.controlword[i])
            self.controlword[i] = cw
            self._target_counts[i] = target
            self.frames.pack(i, cw, target)
            try:
                send(self.frames.rpdo[i])
            except (can.CanError, OSError):
                self.tx_dropped += 1
        try:
            send(self.frames.sync)
        except (can.CanError, OSError):
            self.tx_dropped += 1
        if self.cycle % self._hb_every == 0:
            try:
                send(self.frames.heartbeat)
                self._hb_sent_at = time.monotonic()  # the producer thread stays silent
            except (can.CanError, OSError):
                self.tx_dropped += 1
        self.cycle += 1
        for i in range(n):
            self.tpdo_age[i] += 1
            self.current_age[i] += 1
            self.hb_age[i] += 1

    def poll(self) -> int:
        """Drain received frames without blocking; returns how many were read."""
        count = 0
        if self.bus_failed:
            return count
        recv = self.bus.recv
        route = self.router.table.get
        while True:
            try:
                msg = recv(0.0)
            except can.CanError as exc:  # a bus-level error: count it, stop draining this tick
                self.rx_errors += 1
                log.debug("bus receive error: %s", exc)
                break
            except Exception as exc:  # the transport itself failed (server gone, socket reset)
                self.bus_failed = f"CAN bus receive failed: {exc!r}"
                for i in range(len(self.node_ids)):
                    self.lost[i] = self.bus_failed
                self._enter_safe_state(SafeCause.BUS, self.bus_failed)
                if not self._armed:  # bring-up or a set-up step: it cannot go on
                    raise Epos4Error(self.bus_failed) from exc
                # in operation the safe state says it: the caller stops on it
                return count
            if msg is None:
                break
            count += 1
            hit = route(msg.arbitration_id)
            if hit is None or msg.is_error_frame or msg.is_remote_frame:
                continue
            kind, i = hit
            try:
                self._on_frame(kind, i, msg.data)
            except (pf.PdoFrameError, EmcyFrameError) as exc:
                self.rx_bad += 1
                log.debug("bad frame 0x%03X: %s", msg.arbitration_id, exc)
        self.rx_frames += count
        if self._cyclic:
            self._check_links()
            if not self._armed and self.goal == State.OPERATION_ENABLED and \
                    all(s == State.OPERATION_ENABLED for s in self.state) and not any(self.lost):
                self._armed = True
        return count

    def tpdos_fresh(self) -> bool:
        """True when every TPDO of the last SYNC has arrived: each drive's TPDO1, and its TPDO2
        (current) when one was due, i.e. ``CURRENT_EVERY_N_SYNC`` SYNCs after the last one.

        The drive sends TPDO2 just after TPDO1, so waiting for TPDO1 alone would let the
        current of a due SYNC arrive a tick late or not, depending on the machine's speed.
        """
        return not any(self._tpdo_late(i) for i in range(len(self.node_ids)))

    def late_nodes(self) -> list[int]:
        """Node IDs whose TPDOs of the last SYNC have not all arrived (see tpdos_fresh)."""
        return [nid for i, nid in enumerate(self.node_ids) if self._tpdo_late(i)]

    def _tpdo_late(self, i: int) -> bool:
        """Drive i's TPDO1 of the last SYNC, or its TPDO2 due with that SYNC, is missing."""
        if self._cyclic and self.nmt_state[i] != 0x05 and self.lost[i]:
            return False  # it left operational (a reset, a stop): it sends no TPDO to wait for
        return bool(self.tpdo_age[i]) or (self._current_seen[i]
                                          and self.current_age[i] == pf.CURRENT_EVERY_N_SYNC)

    def wait_for_tpdos(self, timeout: float) -> bool:
        """Poll until every TPDO of the last SYNC arrived (:meth:`tpdos_fresh`), or ``timeout``
        s passed.

        For lockstep loops (one SYNC = one simulated cycle) and measurements; a real-time loop
        just calls :meth:`poll` once per cycle. Waits on the bus's file descriptor when it
        has one, else in 50 us sleeps. Returns True when all TPDOs are fresh.
        """
        deadline = time.monotonic() + timeout
        try:
            fd = self.bus.fileno()
        except (AttributeError, NotImplementedError, OSError):
            fd = -1
        while True:
            self.poll()
            if self.tpdos_fresh():
                return True
            if self.bus_failed:
                return False
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            if isinstance(fd, int) and fd >= 0:
                select.select([fd], [], [], left)
            else:
                time.sleep(min(left, 5e-5))

    def _on_frame(self, kind: int, i: int, data: bytearray) -> None:
        if kind == pf.KIND_TPDO1:
            sw, pos = pf.parse_tpdo1(data)
            self.statusword[i] = sw
            st = cia402.decode_state(sw)
            self.state[i] = st
            self.position_counts[i] = pos
            self.position_mm[i] = pos / self.units.counts_per_mm
            self.tpdo_age[i] = 0
            self._hold_counts[i] = pos
            if st == State.FAULT and self._armed:
                self._enter_safe_state(SafeCause.FAULT, f"node {self.node_ids[i]} reports FAULT")
        elif kind == pf.KIND_TPDO2:
            self.current_ma[i] = pf.parse_tpdo2(data)
            self.current_age[i] = 0
            self._current_seen[i] = True
        elif kind == pf.KIND_EMCY:
            msg = parse_emcy(self.node_ids[i], data)
            self.emcy_log.append(msg)
            if msg.is_reset:
                return
            self.fault[i] = msg
            self._enter_safe_state(SafeCause.EMCY, str(msg))
        elif kind == pf.KIND_HEARTBEAT:
            if len(data) != 1:
                raise pf.PdoFrameError(f"heartbeat has {len(data)} bytes, expected 1")
            state = data[0] & 0x7F
            self.hb_age[i] = 0
            prev = self.nmt_state[i]
            self.nmt_state[i] = state
            if state == 0x00:  # boot-up: it was reset, and a drive that boots is disabled
                self.state[i] = State.SWITCH_ON_DISABLED
            if self._cyclic and state != 0x05 and prev == 0x05:
                self.lost[i] = f"NMT state {NMT_NAMES.get(state, hex(state))}"
                cause = SafeCause.REBOOTED if state == 0x00 else SafeCause.LEFT_OPERATIONAL
                self._enter_safe_state(cause, f"node {self.node_ids[i]} left operational "
                                       f"({self.lost[i]})")

    def _check_links(self) -> None:
        """Mark drives whose heartbeat or TPDO1 is overdue. Once armed a loss is latched; while
        enabling it is re-evaluated every poll (and reported if enabling times out)."""
        for i in range(len(self.node_ids)):
            if self.lost[i] and self._armed:
                continue
            if self.hb_age[i] > self.heartbeat_limit:
                self.lost[i] = f"no heartbeat for {self.hb_age[i]} cycles"
                cause = SafeCause.HEARTBEAT_LOST
            elif self.tpdo_age[i] > self.tpdo_limit:
                self.lost[i] = f"no TPDO for {self.tpdo_age[i]} cycles"
                cause = SafeCause.TPDO_LOST
            else:
                if not self._armed:
                    self.lost[i] = ""
                continue
            self._enter_safe_state(cause, f"node {self.node_ids[i]} lost: {self.lost[i]}")

    # ================================================================== status / shutdown
    def status(self, i: int) -> DriveStatus:
        """Snapshot of drive i (tendon i+1)."""
        return DriveStatus(self.node_ids[i], self.state[i], self.statusword[i],
                           float(self.position_mm[i]), int(self.current_ma[i]),
                           self.nmt_state[i], self.fault[i], self.lost[i])

    @property
    def all_enabled(self) -> bool:
        """True when every drive reports operation enabled and the driver is not in safe state."""
        return not self.safe_state and all(s == State.OPERATION_ENABLED for s in self.state)

    def shutdown(self, timeout: float = 1.0) -> None:
        """Quick stop, then disable voltage; switch the heartbeat consumers off; pre-op; then
        stop the master-heartbeat thread."""
        if not self._cyclic:
            self.stop_heartbeat()
            return
        if self.bus_failed:  # nothing reaches them: their heartbeat consumers stop them
            log.warning("shutdown: %s; the drives' heartbeat consumers stop them",
                        self.bus_failed)
            self._cyclic = False
            self.stop_heartbeat()
            return
        self.goal = State.QUICK_STOP_ACTIVE
        try:
            self._run_until(lambda: all(s != State.OPERATION_ENABLED for s in self.state),
                            timeout, "quick stop")
        except Epos4Error as exc:
            log.warning("shutdown: %s", exc)
        self.goal = State.SWITCH_ON_DISABLED
        try:
            self._run_until(lambda: all(s in (State.SWITCH_ON_DISABLED, State.FAULT, None)
                                        for s in self.state), timeout, "disabled")
        except Epos4Error as exc:
            log.warning("shutdown: %s", exc)
        self._cyclic = False
        self._start_network()
        try:
            for node_id in self.node_ids:
                try:
                    self._sdo_write(self._nodes[node_id], eod.CONSUMER_HEARTBEAT, 1, 0)
                except SdoConfigError as exc:
                    log.warning("shutdown: %s", exc)
            self.network.send_message(0, bytes([0x80, 0]))  # NMT pre-operational
        finally:
            self._stop_network()
            self.stop_heartbeat()  # the consumers are off: the drives no longer expect it
